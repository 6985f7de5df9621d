"""Live control from python-osc (no koma code): sends one OSC message per argument group to
127.0.0.1:PORT. Usage: osc_control.py PORT ADDRESS [ARG...] [-- ADDRESS [ARG...]]...; an
argument that parses as an int is sent as one, else as a string."""
import sys

from pythonosc.udp_client import SimpleUDPClient

client = SimpleUDPClient("127.0.0.1", int(sys.argv[1]))
groups, cur = [], []
for a in sys.argv[2:]:
    if a == "--":
        groups.append(cur)
        cur = []
    else:
        cur.append(a)
groups.append(cur)
for address, *args in groups:
    client.send_message(address, [int(a) if a.lstrip("-").isdigit() else a for a in args])
