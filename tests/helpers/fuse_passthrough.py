"""A minimal FUSE passthrough filesystem in plain Python (no libfuse), whose files refuse shared memory
maps, as network and some FUSE filesystems do: the kind of folder on which SQLite's WAL cannot work.

Every file is opened with FOPEN_DIRECT_IO, and the kernel then refuses `mmap(MAP_SHARED)` on it (ENODEV);
reads, writes, truncation, fsync and POSIX locks (handled by the kernel, since the server does not ask
for them) work as on a local disk. Only what SQLite and Python need is implemented.

    unshare -m python fuse_passthrough.py BACKING_DIR MOUNTPOINT -- COMMAND ...

mounts BACKING_DIR at MOUNTPOINT (root and a private mount namespace needed), runs COMMAND, and prints
one JSON line {"rc", "stdout", "stderr"}; the mount goes away with the namespace.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import stat
import struct
import subprocess
import sys
import threading

FOPEN_DIRECT_IO = 1
IN_HEADER = struct.Struct("<IIQQIIII")  # len, opcode, unique, nodeid, uid, gid, pid, padding
OUT_HEADER = struct.Struct("<IiQ")  # len, error, unique
ATTR = struct.Struct("<QQQQQQIIIIIIIIII")  # ino size blocks atime mtime ctime *nsec(3) mode nlink uid gid rdev blksize flags
LOOKUP, FORGET, GETATTR, SETATTR, UNLINK, OPEN, READ, WRITE, STATFS, RELEASE, FSYNC = 1, 2, 3, 4, 10, 14, 15, 16, 17, 18, 20
FLUSH, INIT, ACCESS, CREATE, INTERRUPT, DESTROY, BATCH_FORGET, MKNOD = 25, 26, 34, 35, 36, 38, 42, 8
NO_REPLY = (FORGET, BATCH_FORGET, INTERRUPT)


class Server:
    def __init__(self, backing: str, fd: int):
        self.fd = fd
        self.paths = {1: backing}
        self.ids = {backing: 1}
        self.files: dict[int, int] = {}

    # -- helpers ---------------------------------------------------------------------------------

    def node(self, path: str) -> int:
        if path not in self.ids:
            self.ids[path] = len(self.paths) + 1
            self.paths[self.ids[path]] = path
        return self.ids[path]

    @staticmethod
    def attr(st: os.stat_result) -> bytes:
        return ATTR.pack(
            st.st_ino, st.st_size, st.st_blocks, int(st.st_atime), int(st.st_mtime), int(st.st_ctime),
            st.st_atime_ns % 10**9, st.st_mtime_ns % 10**9, st.st_ctime_ns % 10**9,
            st.st_mode, st.st_nlink, st.st_uid, st.st_gid, st.st_rdev, 4096, 0,
        )

    def entry(self, path: str) -> bytes:
        st = os.lstat(path)
        return struct.pack("<QQQQII", self.node(path), 0, 0, 0, 0, 0) + self.attr(st)

    def reply(self, unique: int, payload: bytes = b"", error: int = 0) -> None:
        os.write(self.fd, OUT_HEADER.pack(OUT_HEADER.size + len(payload), -error, unique) + payload)

    # -- the loop --------------------------------------------------------------------------------

    def serve(self) -> None:
        while True:
            try:
                msg = os.read(self.fd, 1 << 21)
            except OSError as e:
                if e.errno in (errno.EINTR, errno.EAGAIN, errno.ENOENT):
                    continue
                return  # ENODEV: unmounted
            length, op, unique, nodeid, _uid, _gid, _pid, _ = IN_HEADER.unpack_from(msg)
            body = msg[IN_HEADER.size:length]
            if op in NO_REPLY:
                continue
            try:
                payload = self.handle(op, nodeid, body)
                self.reply(unique, payload)
            except OSError as e:
                self.reply(unique, error=e.errno or errno.EIO)
            if op == DESTROY:
                return

    def handle(self, op: int, nodeid: int, body: bytes) -> bytes:
        path = self.paths.get(nodeid)
        if op == INIT:
            major, minor = struct.unpack_from("<II", body)
            return struct.pack("<IIIIHHIIHHI28x", 7, min(minor, 31), 0, 0, 16, 12, 1 << 17, 1, 32, 0, 0)
        if op == LOOKUP:
            name = body.split(b"\0", 1)[0].decode()
            return self.entry(os.path.join(path, name))
        if op in (GETATTR, SETATTR):
            if op == SETATTR:
                valid, _, fh, size = struct.unpack_from("<IIQQ", body)
                mode = struct.unpack_from("<I", body, 68)[0]
                if valid & 8:  # FATTR_SIZE
                    os.truncate(path, size)
                if valid & 1:  # FATTR_MODE
                    os.chmod(path, stat.S_IMODE(mode))
            return struct.pack("<QII", 0, 0, 0) + self.attr(os.lstat(path))
        if op == OPEN:
            flags = struct.unpack_from("<I", body)[0]
            fh = os.open(path, flags & ~(os.O_CREAT | os.O_EXCL | os.O_TRUNC | os.O_NOCTTY))
            self.files[fh] = fh
            return struct.pack("<QII", fh, FOPEN_DIRECT_IO, 0)
        if op == CREATE:
            flags, mode = struct.unpack_from("<II", body)
            name = body[16:].split(b"\0", 1)[0].decode()
            full = os.path.join(path, name)
            fh = os.open(full, flags | os.O_CREAT, stat.S_IMODE(mode))
            self.files[fh] = fh
            return self.entry(full) + struct.pack("<QII", fh, FOPEN_DIRECT_IO, 0)
        if op == MKNOD:
            mode = struct.unpack_from("<I", body)[0]
            name = body[16:].split(b"\0", 1)[0].decode()
            full = os.path.join(path, name)
            os.close(os.open(full, os.O_CREAT | os.O_EXCL | os.O_WRONLY, stat.S_IMODE(mode)))
            return self.entry(full)
        if op == READ:
            fh, offset, size = struct.unpack_from("<QQI", body)
            return os.pread(fh, size, offset)
        if op == WRITE:
            fh, offset, size = struct.unpack_from("<QQI", body)
            n = os.pwrite(fh, body[40:40 + size], offset)
            return struct.pack("<II", n, 0)
        if op == RELEASE:
            fh = struct.unpack_from("<Q", body)[0]
            if self.files.pop(fh, None) is not None:
                os.close(fh)
            return b""
        if op == FSYNC:
            fh = struct.unpack_from("<Q", body)[0]
            os.fsync(fh)
            return b""
        if op in (FLUSH, ACCESS, DESTROY):
            return b""
        if op == UNLINK:
            os.unlink(os.path.join(path, body.split(b"\0", 1)[0].decode()))
            return b""
        if op == STATFS:
            s = os.statvfs(path)
            return struct.pack("<QQQQQIIII24x", s.f_blocks, s.f_bfree, s.f_bavail, s.f_files, s.f_ffree, s.f_bsize, 255, s.f_frsize, 0)
        raise OSError(errno.ENOSYS, "not implemented")


def mount(backing: str, target: str) -> Server:
    fd = os.open("/dev/fuse", os.O_RDWR)
    libc = ctypes.CDLL(None, use_errno=True)
    mode = os.stat(backing).st_mode
    opts = f"fd={fd},rootmode={mode & 0o170000:o},user_id=0,group_id=0".encode()
    if libc.mount(b"mbq-nomap", target.encode(), b"fuse", ctypes.c_ulong(0), opts) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"mount fuse: {os.strerror(err)}")
    server = Server(os.path.realpath(backing), fd)
    threading.Thread(target=server.serve, daemon=True).start()
    return server


def main(argv: list[str]) -> int:
    backing, target, sep, *cmd = argv
    assert sep == "--" and cmd
    mount(backing, target)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    print(json.dumps({"rc": r.returncode, "stdout": r.stdout, "stderr": r.stderr}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
