import subprocess, sys, time, signal, os
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=dict(os.environ, KOMA_LOG="info"))
line = b""
while b"listening" not in line:
    line = p.stderr.readline()
    if not line: break
time.sleep(0.5)
t0 = time.time(); p.send_signal(signal.SIGTERM)
out = []
for l in p.stderr:
    out.append("%.3f %s" % (time.time() - t0, l.decode().rstrip()))
try:
    p.wait(timeout=30); print("exited %.3f s after SIGTERM, code %s" % (time.time() - t0, p.returncode))
except subprocess.TimeoutExpired:
    print("still running 30 s after SIGTERM"); p.kill()
print("\n".join(out[-3:]))
