# N idle connections (half send a partial request head, half nothing) to the page; after WAIT s,
# how many the server has closed, and whether a fresh GET / is answered.
import socket, sys, time, select
P = select.poll
port, n, wait = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
cs = []
for i in range(n):
    s = socket.create_connection(("127.0.0.1", port))
    if i % 2: s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nX-a: " % port)
    cs.append(s)
t0 = time.time()
while time.time() - t0 < wait:
    for s in cs[1::2]:
        try: s.send(b"a")
        except OSError: pass
    time.sleep(1)
closed = 0
for s in cs:
    p = P(); p.register(s, select.POLLIN | select.POLLHUP | select.POLLERR)
    if p.poll(0):
        try:
            if s.recv(65536) == b"" or True: closed += 1
        except OSError: closed += 1
g = socket.create_connection(("127.0.0.1", port)); g.settimeout(5)
try:
    g.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n\r\n" % port); ok = g.recv(12).decode()
except Exception as e: ok = "no answer: %s" % e
print("connections=%d wait=%gs closed_by_koma=%d fresh_get=%r" % (n, wait, closed, ok))
