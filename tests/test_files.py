"""Atomic outputs: a writer that fails leaves neither a file under the final name nor temporary litter."""

import re
from pathlib import Path

import numpy as np
import pytest

from shared import files
from shared.files import atomic_write, save_npy, save_npz, write_image, write_text

REPO = Path(__file__).resolve().parents[1]


class Boom(RuntimeError):
    def __init__(self):
        super().__init__("injected failure")


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_file_handle_writer_raising_midway_leaves_nothing(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(Boom, match="^injected failure$"):
        with atomic_write(target, "wb") as fh:
            fh.write(b"half of it")
            raise Boom()
    assert _names(tmp_path) == []


def test_failed_rewrite_keeps_the_previous_file(tmp_path):
    target = tmp_path / "notes.txt"
    write_text(target, "version 1\n")
    with pytest.raises(Boom, match="^injected failure$"):
        with atomic_write(target, "w") as fh:
            fh.write("version 2, cut sh")
            raise Boom()
    assert target.read_text() == "version 1\n"
    assert _names(tmp_path) == ["notes.txt"]


def test_path_writer_gets_the_final_suffix_and_must_write(tmp_path):
    seen = []
    with atomic_write(tmp_path / "frame.png") as tmp:
        seen.append(tmp)
        assert tmp.parent == tmp_path and tmp.suffix == ".png" and not tmp.exists()
        tmp.write_bytes(b"png")
    assert (tmp_path / "frame.png").read_bytes() == b"png" and not seen[0].exists()
    with pytest.raises(OSError, match="no file"):
        with atomic_write(tmp_path / "nothing.png"):
            pass
    assert _names(tmp_path) == ["frame.png"]


def test_save_npz_appends_the_suffix_like_numpy(tmp_path):
    out = save_npz(tmp_path / "result", a=np.arange(3))
    assert out == tmp_path / "result.npz"
    assert save_npz(tmp_path / "b.npz", a=np.ones(2)) == tmp_path / "b.npz"
    with np.load(out) as z:
        assert z["a"].tolist() == [0, 1, 2]
    assert save_npy(tmp_path / "k", np.eye(3)) == tmp_path / "k.npy"
    assert np.load(tmp_path / "k.npy").shape == (3, 3)
    assert _names(tmp_path) == ["b.npz", "k.npy", "result.npz"]


def test_save_npz_failing_inside_numpy_leaves_nothing(tmp_path, monkeypatch):
    def partial_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 partial zip")
        raise Boom()

    monkeypatch.setattr(files.np, "savez", partial_savez)
    with pytest.raises(Boom, match="^injected failure$"):
        save_npz(tmp_path / "feats.npz", feats=np.zeros(4))
    assert _names(tmp_path) == []


def test_image_writer_raises_instead_of_returning_false(tmp_path):
    write_image(tmp_path / "ok.png", np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(OSError, match="could not write"):
        write_image(tmp_path / "bad.nosuchformat", np.zeros((4, 5, 3), np.uint8))
    assert _names(tmp_path) == ["ok.png"]


def test_recording_that_fails_midway_leaves_nothing(tmp_path, synth_scene):
    from shared.apps.viz import write_recording

    _, views, _ = synth_scene

    def views_then_failure():
        yield views[0]
        raise Boom()  # after the recording has started writing

    with pytest.raises(Boom, match="^injected failure$"):
        write_recording(tmp_path / "scene.rrd", views_then_failure(), {})
    assert _names(tmp_path) == []
    out = write_recording(tmp_path / "scene.rrd", views[:1], {"pts": (np.zeros((3, 3)), np.zeros((3, 3), np.uint8))})
    assert out.read_bytes()[:4] == b"RRF2" and _names(tmp_path) == ["scene.rrd"]


def test_dataset_and_mesh_writers_leave_no_temporary_files(tmp_path, synth_scene):
    from shared.core.mesh import read_ply, write_ply

    scene, _, _ = synth_scene
    scene.write(tmp_path / "scene")
    write_ply(tmp_path / "m.ply", np.zeros((3, 3), np.float32), np.array([[0, 1, 2]]), None)
    assert read_ply(tmp_path / "m.ply")[1].tolist() == [[0, 1, 2]]
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(written) >= 4 * 5 + 2
    assert not [p for p in written if p.name.startswith(".") or ".tmp" in p.name]


# Writes that are not tool outputs: benchmark scratch model folders and /proc (bench), and the URDF the
# robot description renders for the kinematics library. Recordings are streamed instead: a file being
# recorded must be readable while it grows and after a crash (complete chunks, shared/recording/mcapio.py).
# Recordings and process logs are appended to while they are read (crash-safe by flushing, not by renaming).
_EXEMPT = {"shared/files.py", "shared/apps/bench/common.py", "shared/apps/bench/suites.py", "shared/robot/description.py", "shared/recording/mcapio.py",
           "shared/apps/deployment.py"}
_DIRECT_WRITE = re.compile(r"np\.savez(_compressed)?\(|np\.save\(|cv2\.imwrite\(|\.write_text\(|\.write_bytes\("
                           r"|\bopen\([^)]*[\"'][wax]b?[\"']|\.tofile\(|torch\.save\(")


def test_every_output_goes_through_atomic_write():
    offenders = []
    for path in sorted([*REPO.glob("shared/**/*.py"), *REPO.glob("services/**/*.py")]):
        rel = path.relative_to(REPO).as_posix()
        if rel in _EXEMPT:
            continue
        for no, line in enumerate(path.read_text().splitlines(), 1):
            if _DIRECT_WRITE.search(line):
                offenders.append(f"{rel}:{no}: {line.strip()}")
    assert not offenders, "write through shared.files instead:\n" + "\n".join(offenders)
