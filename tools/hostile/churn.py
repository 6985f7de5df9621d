# A koma-native sender that flips between two skeletons every frame (60 fps) for SECS s.
import socket, sys, time
sys.path.insert(0, __import__("os").path.dirname(__file__)); from oscs import *
port, secs = int(sys.argv[1]), float(sys.argv[2])
sk = [hierarchy(2), hierarchy(3)]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0 = time.time(); k = 0
while time.time() - t0 < secs:
    j = k % 2
    s.sendto(skeleton("churn", 1/60, sk[j]), ("127.0.0.1", port))
    s.sendto(frame("churn", k, k / 60, [float(k % 7)] * (12 + 6 * j)), ("127.0.0.1", port))
    k += 1
    time.sleep(max(0, t0 + k / 60 - time.time()))
s.sendto(end("churn"), ("127.0.0.1", port))
print("frames", k)
