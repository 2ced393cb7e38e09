"""The Python side of the MCAP read benchmark: mcap-ros2-support decoding every message.

    python bench/mcap_read.py REPEAT FILE...

Prints one JSON line: messages, bytes, wall and CPU seconds.
"""
import json
import os
import resource
import sys
import time

from mcap_ros2.reader import read_ros2_messages


def main():
    repeat, files = int(sys.argv[1]), sys.argv[2:]
    t0 = time.time()
    c0 = resource.getrusage(resource.RUSAGE_SELF)
    n = 0
    size = 0
    for _ in range(repeat):
        for f in files:
            for _m in read_ros2_messages(f):
                n += 1
            size += os.path.getsize(f)
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    wall = time.time() - t0
    c = (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)
    print(json.dumps({"messages": n, "bytes": size, "wall_s": wall, "cpu_s": c, "per_s": n / wall, "per_cpu_s": n / c}))


if __name__ == "__main__":
    main()
