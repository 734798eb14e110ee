"""The operator's local channel to the arm service (the Unix socket `d3f arm clear-estop` talks to): only its
owner may reach it. A directory others may write to or that someone else owns is refused, so is a path that
is not a socket; a peer of another uid is refused by its credentials even when the file modes would let it
connect, and the command never runs."""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import subprocess
import tempfile
from pathlib import Path

import pytest

from shared.robot import operator
from shared.robot.operator import OperatorError, OperatorServer, operator_request

OTHER_UID = 65534  # nobody
SYSTEM_PYTHON = "/usr/bin/python3"


class Handler:
    def __init__(self):
        self.calls: list[tuple[str, str]] = []

    def __call__(self, command: str, source: str) -> dict:
        self.calls.append((command, source))
        return {"ok": True, "message": f"did {command}"}


@pytest.fixture
def server(tmp_path):
    handler = Handler()
    srv = OperatorServer(tmp_path / "op" / "arm.sock", handler)
    yield srv, handler
    srv.close()


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.lstat().st_mode)


def test_the_socket_is_0600_in_a_0700_directory_and_serves_its_owner(server):
    srv, handler = server
    assert stat.S_ISSOCK(srv.path.lstat().st_mode)
    assert _mode(srv.path) == 0o600 and _mode(srv.path.parent) == 0o700
    reply = operator_request(srv.path, "clear-estop")
    assert reply == {"ok": True, "message": "did clear-estop"}
    assert handler.calls == [("clear-estop", f"operator (uid {os.getuid()}, pid {os.getpid()}) via {srv.path}")]


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o702, 0o1777])
def test_a_directory_others_may_write_to_is_refused(tmp_path, mode):
    d = tmp_path / "op"
    d.mkdir()
    os.chmod(d, mode)
    with pytest.raises(OperatorError, match=rf"^{d} is writable by other users \(mode {oct(mode & 0o777)}\); "
                                             r"make it 0700$"):
        OperatorServer(d / "arm.sock", Handler())
    assert not (d / "arm.sock").exists()


def test_a_directory_someone_else_owns_is_refused(tmp_path, monkeypatch):
    d = tmp_path / "op"
    d.mkdir(mode=0o700)
    if os.geteuid() == 0:
        os.chown(d, OTHER_UID, OTHER_UID)  # really someone else's
        owner, me = OTHER_UID, 0
    else:  # unprivileged: this process pretends to be someone else instead
        owner, me = os.getuid(), os.getuid() + 1
        monkeypatch.setattr(operator.os, "getuid", lambda: me)
    with pytest.raises(OperatorError, match=rf"^{d} belongs to uid {owner}, not to this user \({me}\)$"):
        OperatorServer(d / "arm.sock", Handler())
    monkeypatch.undo()
    assert not (d / "arm.sock").exists()


@pytest.mark.parametrize("kind", ["file", "symlink"])
def test_a_path_that_is_not_a_socket_is_never_replaced(tmp_path, kind):
    d = tmp_path / "op"
    d.mkdir(mode=0o700)
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    path = d / "arm.sock"
    if kind == "file":
        shutil.copy(target, path)
    else:
        path.symlink_to(target)
    with pytest.raises(OperatorError, match=rf"^{path} exists and is not a socket; refusing to replace it$"):
        OperatorServer(path, Handler())
    assert path.is_symlink() == (kind == "symlink") and path.read_text() == "keep me"
    assert target.read_text() == "keep me"


def test_a_stale_socket_of_a_previous_run_is_replaced(tmp_path):
    path = tmp_path / "op" / "arm.sock"
    path.parent.mkdir(mode=0o700)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as dead:
        dead.bind(str(path))  # a server that died without cleaning up: the socket file stays
    assert stat.S_ISSOCK(path.lstat().st_mode)
    handler = Handler()
    srv = OperatorServer(path, handler)
    try:
        assert operator_request(path, "status")["ok"] is True and [c for c, _ in handler.calls] == ["status"]
    finally:
        srv.close()


def test_a_peer_of_another_uid_is_refused_and_the_command_never_runs(server, monkeypatch):
    srv, handler = server
    monkeypatch.setattr(operator, "_peer", lambda conn: (4242, 4242, 4242))
    reply = operator_request(srv.path, "clear-estop")
    assert reply == {"ok": False, "message": "uid 4242 may not operate this arm"}
    assert handler.calls == []
    monkeypatch.setattr(operator, "_peer", lambda conn: (4243, 0, 0))  # root may
    assert operator_request(srv.path, "estop")["ok"] is True
    assert handler.calls == [("estop", f"operator (uid 0, pid 4243) via {srv.path}")]


def test_unknown_commands_are_refused_on_both_ends(server):
    srv, handler = server
    with pytest.raises(OperatorError, match=r"^unknown operator command 'reboot'"):
        operator_request(srv.path, "reboot")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(srv.path))
        s.sendall(b"clear_estop please\n")
        reply = json.loads(s.makefile().readline())
    assert reply["ok"] is False and reply["message"].startswith("unknown operator command 'clear_estop please'")
    assert handler.calls == []


CLIENT = """
import json, socket, sys
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.settimeout(5)
try:
    s.connect(sys.argv[1])
except OSError as exc:
    print(json.dumps({"connect_error": type(exc).__name__}))
    sys.exit(0)
s.sendall(b"clear-estop\\n")
print(s.makefile().readline().strip())
"""


def _as_other_user(path: Path) -> dict:
    out = subprocess.run([SYSTEM_PYTHON, "-I", "-c", CLIENT, str(path)], user=OTHER_UID, group=OTHER_UID,
                         extra_groups=[], cwd="/", capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.skipif(os.geteuid() != 0 or not os.access(SYSTEM_PYTHON, os.X_OK),
                    reason="needs root (to run a client as another user) and the system python")
def test_another_user_is_kept_out_by_the_modes_then_by_its_credentials():
    """A real process of uid 65534: the 0700 directory stops it, then the 0600 socket; with both opened on
    purpose it connects, and the peer-credential check still refuses it."""
    base = Path(tempfile.mkdtemp(prefix="d3f-op-"))
    try:
        os.chmod(base, 0o755)  # so that only the server's own modes stand in the way
        handler = Handler()
        srv = OperatorServer(base / "op" / "arm.sock", handler)
        try:
            assert _as_other_user(srv.path) == {"connect_error": "PermissionError"}  # the directory's 0700
            os.chmod(srv.path.parent, 0o755)
            assert _as_other_user(srv.path) == {"connect_error": "PermissionError"}  # the socket's 0600
            os.chmod(srv.path, 0o666)
            assert _as_other_user(srv.path) == {"ok": False, "message": f"uid {OTHER_UID} may not operate this arm"}
            assert handler.calls == []
            assert operator_request(srv.path, "status")["ok"] is True  # the control: its owner still may
            assert [c for c, _ in handler.calls] == ["status"]
        finally:
            srv.close()
    finally:
        shutil.rmtree(base, ignore_errors=True)
