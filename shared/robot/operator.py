"""The operator's local channel to the arm service: a Unix-domain socket on the robot host.

Clearing the e-stop re-arms the arm, so it must come from the person at the robot, never from the network:
the socket lives in a directory only its owner may enter (0700), the socket itself is 0600, and every
connection's peer credentials (SO_PEERCRED) are checked against the service's own user (or root). One request
per connection: a line with a command (`clear-estop`, `estop`, `status`), answered by one JSON line
{"ok": bool, "message": str, ...}.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import stat
import struct
import threading
from pathlib import Path
from typing import Callable

log = logging.getLogger("d3f.operator")

COMMANDS = ("clear-estop", "estop", "status")
MAX_REQUEST_BYTES = 256


class OperatorError(RuntimeError):
    pass


def default_socket_path(rig: str, arm_id: str) -> Path:
    """$XDG_RUNTIME_DIR/d3f/arm-<rig>-<arm_id>.sock, or /tmp/d3f-<uid>/... where there is no runtime dir."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) / "d3f" if runtime else Path("/tmp") / f"d3f-{os.getuid()}"
    return base / f"arm-{rig}-{arm_id}.sock"


def _private_dir(path: Path) -> None:
    """Create the socket's directory 0700, or refuse one that someone else owns or others may write to."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid():
        raise OperatorError(f"{path} belongs to uid {st.st_uid}, not to this user ({os.getuid()})")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise OperatorError(f"{path} is writable by other users (mode {oct(st.st_mode & 0o777)}); "
                            f"make it 0700")


def _peer(conn: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a Unix socket."""
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)


class OperatorServer:
    """Serves operator commands on `path`; `handler(command, source) → dict` runs them (in this server's
    thread), `source` describing the peer (uid, pid)."""

    def __init__(self, path: str | Path, handler: Callable[[str, str], dict]):
        self.path = Path(path)
        self.handler = handler
        _private_dir(self.path.parent)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(self.path.lstat().st_mode):
                raise OperatorError(f"{self.path} exists and is not a socket; refusing to replace it")
            self.path.unlink()  # a stale socket of a previous run
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            self._sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        self._sock.listen(4)
        self._sock.settimeout(0.2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="operator-socket", daemon=True)
        self._thread.start()
        log.info("operator channel on %s", self.path)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                if self._stop.is_set():
                    return
                raise
            with conn:
                conn.settimeout(2.0)
                try:
                    self._answer(conn)
                except Exception as exc:  # a bad client must not stop the channel
                    log.warning("operator request failed: %s", exc)

    def _answer(self, conn: socket.socket) -> None:
        pid, uid, _ = _peer(conn)
        # The request is read (bounded) before any answer, a refusal included: closing on a request not yet
        # read would make the client's write fail and lose the refusal (a broken pipe instead of the reason).
        data = b""
        while b"\n" not in data and len(data) <= MAX_REQUEST_BYTES:
            chunk = conn.recv(MAX_REQUEST_BYTES)
            if not chunk:
                break
            data += chunk
        if uid not in (os.getuid(), 0):
            log.warning("operator request from uid %d (pid %d) refused", uid, pid)
            conn.sendall(json.dumps({"ok": False, "message": f"uid {uid} may not operate this arm"}).encode() + b"\n")
            return
        command = data.split(b"\n", 1)[0].decode("utf-8", "replace").strip()
        if command not in COMMANDS:
            reply = {"ok": False, "message": f"unknown operator command {command[:40]!r}; one of {COMMANDS}"}
        else:
            reply = self.handler(command, f"operator (uid {uid}, pid {pid}) via {self.path}")
        conn.sendall(json.dumps(reply).encode() + b"\n")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._sock.close()
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def operator_request(path: str | Path, command: str, timeout_s: float = 5.0) -> dict:
    """Send one operator command to the arm service on this host and return its reply."""
    if command not in COMMANDS:
        raise OperatorError(f"unknown operator command {command!r}; one of {COMMANDS}")
    path = Path(path)
    if not path.exists():
        raise OperatorError(f"no arm service socket at {path}: is the arm service running on this host?")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(str(path))
            s.sendall(command.encode() + b"\n")
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        except OSError as exc:
            raise OperatorError(f"could not reach the arm service at {path}: {exc}") from None
    try:
        return json.loads(data.decode())
    except ValueError:
        raise OperatorError(f"the arm service at {path} sent an unreadable reply") from None
