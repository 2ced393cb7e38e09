"""Runs a command on a pseudo-terminal and records what a user would see on the screen.

Usage: terminal.py COLUMNS ROWS -- COMMAND [ARG...]

The command gets a pty of COLUMNS x ROWS as its stdin, stdout and stderr (so it sees a
terminal, as in an interactive shell, with TERM=xterm-256color). Everything it writes is fed
through pyte's VT100 emulator, and the screen is taken after each read: the screens, each
as its non-blank lines, with consecutive repeats dropped, are printed on stdout as one JSON
object, with the exit code and the bytes written to the terminal.
"""

import errno
import fcntl
import json
import os
import pty
import select
import struct
import subprocess
import sys
import termios

import pyte


def main():
    cols, rows = int(sys.argv[1]), int(sys.argv[2])
    assert sys.argv[3] == "--"
    command = sys.argv[4:]
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
    env = dict(os.environ, TERM="xterm-256color", COLUMNS=str(cols), LINES=str(rows))
    child = subprocess.Popen(
        command, stdin=slave, stdout=slave, stderr=slave, env=env, start_new_session=True
    )
    os.close(slave)
    screen = pyte.Screen(cols, rows)
    stream = pyte.ByteStream(screen)
    screens, written = [], 0
    while True:
        ready, _, _ = select.select([master], [], [], 1.0)
        if not ready:
            if child.poll() is not None:
                break
            continue
        try:
            chunk = os.read(master, 65536)
        except OSError as e:  # EIO: every writer has closed the terminal.
            if e.errno != errno.EIO:
                raise
            break
        if not chunk:
            break
        written += len(chunk)
        stream.feed(chunk)
        shown = [line.rstrip() for line in screen.display if line.strip()]
        if not screens or screens[-1] != shown:
            screens.append(shown)
    code = child.wait()
    json.dump({"exit": code, "bytes": written, "screens": screens}, sys.stdout)


if __name__ == "__main__":
    main()
