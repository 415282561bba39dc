#!/usr/bin/env python3
"""The floor under `sitecrew bench bridge`: what moving a rollout chunk over loopback TCP costs
with nothing else on the way (no Zenoh, no bus, no spool, no copy outside the socket's own).

A sender process writes N frames of a chunk's size into a socket, a receiver reads each into one
buffer; both processes' CPU (user + system) per frame is printed as JSON. docs/benchmarks.md
("More than one machine") compares the bridge's CPU per chunk with it.

    python3 scripts/loopback_floor.py [--frames N] [--bytes B]
"""
import argparse
import json
import os
import resource
import socket
import time

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--frames", type=int, default=400)
# The default scenario's chunk (1,641,088 bytes of payload) and its header.
p.add_argument("--bytes", type=int, default=1_641_088 + 256)
a = p.parse_args()

listener = socket.socket()
listener.bind(("127.0.0.1", 0))
listener.listen(1)
port = listener.getsockname()[1]
pid = os.fork()
if pid == 0:
    s = socket.create_connection(("127.0.0.1", port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    frame = bytes(a.bytes)
    for _ in range(a.frames):
        s.sendall(frame)
    s.recv(1)
    os._exit(0)
conn, _ = listener.accept()
buf = memoryview(bytearray(a.bytes))
before = resource.getrusage(resource.RUSAGE_SELF)
start = time.perf_counter()
for _ in range(a.frames):
    got = 0
    while got < a.bytes:
        got += conn.recv_into(buf[got:], a.bytes - got)
conn.send(b"x")
os.waitpid(pid, 0)
wall = time.perf_counter() - start
me, child = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
receiver = me.ru_utime + me.ru_stime - before.ru_utime - before.ru_stime
sender = child.ru_utime + child.ru_stime
ms = lambda s: round(1e3 * s / a.frames, 3)
print(json.dumps({
    "frames": a.frames,
    "bytes_per_frame": a.bytes,
    "mb_per_s": round(a.frames * a.bytes / wall / 1e6),
    "cpu_ms_per_frame_sender": ms(sender),
    "cpu_ms_per_frame_receiver": ms(receiver),
    "cpu_ms_per_frame": ms(sender + receiver),
}))
