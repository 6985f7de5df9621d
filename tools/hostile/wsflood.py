# N clients each open the previs WebSocket and send one never-finished fragmented binary
# message of TOTAL MiB (1 MiB frames); prints koma's peak RSS while they do.
import socket, sys, threading, time, os, base64
pid, port, n, total = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
host = "127.0.0.1:%d" % port
peak = [0]; stop = [False]
def rss():
    for l in open("/proc/%d/status" % pid):
        if l.startswith("VmRSS"): return int(l.split()[1]) // 1024
def watch():
    while not stop[0]:
        try: peak[0] = max(peak[0], rss())
        except Exception: return
        time.sleep(0.05)
closed = [0]; sent_mb = [0]
def frame(op, fin, payload):
    b0 = (0x80 if fin else 0) | op
    ln = len(payload)
    hdr = bytes([b0]) + (bytes([0x80 | 127]) + ln.to_bytes(8, 'big') if ln > 65535 else bytes([0x80 | 126]) + ln.to_bytes(2, 'big'))
    return hdr + b'\0\0\0\0' + payload  # zero mask: payload unchanged
def client(i):
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(("GET /ws HTTP/1.1\r\nHost: %s\r\nOrigin: http://%s\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\n\r\n" % (host, host, base64.b64encode(os.urandom(16)).decode())).encode())
    head = b""
    while b"\r\n\r\n" not in head:
        c = s.recv(1)
        if not c: closed[0] += 1; return
        head += c
    if not head.startswith(b"HTTP/1.1 101"):
        closed[0] += 1; return
    chunk = b'x' * (1 << 20)
    try:
        s.sendall(frame(2, False, chunk)); sent_mb[0] += 1
        for k in range(total - 1):
            s.sendall(frame(0, False, chunk)); sent_mb[0] += 1
        time.sleep(3)
    except OSError:
        closed[0] += 1
threading.Thread(target=watch, daemon=True).start()
base = rss()
ts = [threading.Thread(target=client, args=(i,)) for i in range(n)]
t0 = time.time()
[t.start() for t in ts]; [t.join() for t in ts]
stop[0] = True
print("clients=%d total_mib=%d rss_before=%dMB peak_rss=%dMB rss_after=%dMB clients_closed=%d mib_sent=%d secs=%.1f" % (n, total, base, peak[0], rss(), closed[0], sent_mb[0], time.time() - t0))
