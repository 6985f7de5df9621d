# One koma-native stream: JOINTS joints x 6 channels at frame_time FT, FRAMES frames sent as fast as the
# socket takes them (a few ms apart in batches); prints koma's RSS before and at the peak.
import socket, sys, time, math
sys.path.insert(0, __import__("os").path.dirname(__file__)); from oscs import *
pid, port, joints, ft, frames = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
def rss():
    for l in open("/proc/%d/status" % pid):
        if l.startswith("VmRSS"): return int(l.split()[1]) // 1024
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
base = rss(); peak = base
s.sendto(skeleton("hr", ft, hierarchy(joints)), ("127.0.0.1", port))
time.sleep(0.2)
n = joints * 6
t0 = time.time()
for k in range(frames):
    v = [math.sin(k * 0.001 + c) for c in range(n)]
    s.sendto(frame("hr", k, k * ft, v), ("127.0.0.1", port))
    if k % 200 == 0:
        time.sleep(0.01); peak = max(peak, rss())
time.sleep(1.0); peak = max(peak, rss())
print("joints=%d channels=%d frame_time=%g frames=%d rss_before=%dMB peak_rss=%dMB secs=%.1f" % (joints, n, ft, frames, base, peak, time.time() - t0))
s.sendto(end("hr"), ("127.0.0.1", port))
