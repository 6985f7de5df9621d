# koma run with its stdout a pipe nobody reads; a replay fills it; then SIGTERM.
import subprocess, sys, time, signal, os
koma, cfg = sys.argv[1], sys.argv[2]
p = subprocess.Popen([koma, "run", "--config", cfg], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, KOMA_LOG="warn"))
time.sleep(1.0)
subprocess.run([koma, "replay", __import__("os").path.join(__import__("os").path.dirname(__file__), "../../tests/data/cmu_131_01.bvh"), "--to", "127.0.0.1:47553", "--speed", "4", "--performers", "6"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
time.sleep(1.0)
t0 = time.time(); p.send_signal(signal.SIGTERM)
try:
    p.wait(timeout=30); print("exited %.3f s after SIGTERM, code %s" % (time.time() - t0, p.returncode))
except subprocess.TimeoutExpired:
    print("still running 30 s after SIGTERM"); p.kill()
print(p.stderr.read().decode()[-600:])
