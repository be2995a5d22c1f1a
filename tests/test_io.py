"""eaip_torch.atomic.write_atomic: outputs are written whole or not at all."""

import os
import stat
import subprocess
import sys
import textwrap

import pytest

from eaip_torch import atomic
from eaip_torch.atomic import write_atomic


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_writes_text_and_bytes_and_makes_the_folder(tmp_path):
    p = tmp_path / "a" / "b" / "out.txt"
    assert write_atomic(p, "héllo") == p
    assert p.read_bytes() == "héllo".encode()
    write_atomic(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    assert sorted(os.listdir(p.parent)) == ["out.txt"]  # no temporary file left


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_permissions_honour_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        p = tmp_path / "f.json"
        write_atomic(p, "{}")
        assert _mode(p) == 0o666 & ~umask, oct(_mode(p))
        # replacing an existing file gives it the same, usual, permissions
        write_atomic(p, "{}")
        assert _mode(p) == 0o666 & ~umask
    finally:
        os.umask(old)


def test_a_failed_rename_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    p = tmp_path / "model.pt"
    p.write_text("old contents")

    def boom(*args, **kwargs):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", boom)
    monkeypatch.setattr(os, "rename", boom)
    with pytest.raises(OSError, match="disk gone"):
        write_atomic(p, "new contents " * 1000)
    assert p.read_text() == "old contents"
    assert os.listdir(tmp_path) == ["model.pt"]


def test_a_failure_mid_write_keeps_the_old_file(tmp_path):
    """A real failure part-way through writing: the file-size limit (RLIMIT_FSIZE) makes the
    kernel refuse bytes past 4 KiB, whatever the writer does. The old file must survive whole
    and no partial file may be left, which writing in place cannot give."""
    resource = pytest.importorskip("resource")
    del resource
    p = tmp_path / "report.md"
    p.write_text("old contents")
    script = textwrap.dedent(
        f"""
        import resource, signal, sys
        from eaip_torch.atomic import write_atomic
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of the signal
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        try:
            write_atomic({str(p)!r}, "x" * 100_000)
        except OSError as err:
            print("failed:", err.errno)
            sys.exit(0)
        sys.exit(3)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, (out.stdout, out.stderr)
    assert "failed" in out.stdout
    assert p.read_text() == "old contents"
    assert os.listdir(tmp_path) == ["report.md"]


def test_a_new_path_that_fails_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "replace", lambda *a, **k: (_ for _ in ()).throw(OSError("no")))
    with pytest.raises(OSError):
        write_atomic(tmp_path / "new.txt", "data")
    assert os.listdir(tmp_path) == []


def test_fsync_is_called_on_the_data_before_the_rename(tmp_path, monkeypatch):
    """A rename can reach the disk before the data it names: without fsync a crash can leave
    an empty file in place of the old one."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.fstat(fd).st_size))
        return real_fsync(fd)

    def replace(src, dst, *args, **kwargs):
        events.append(("replace", os.path.basename(dst)))
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(atomic.os, "fsync", fsync, raising=False)
    monkeypatch.setattr(atomic.os, "replace", replace, raising=False)
    write_atomic(tmp_path / "x.bin", b"12345678")
    names = [e[0] for e in events]
    assert "replace" in names
    before = events[: names.index("replace")]
    # the temporary file's data (8 bytes) were synced before the rename
    assert ("fsync", 8) in before, events


def test_the_temporary_is_hidden_beside_the_target(tmp_path, monkeypatch):
    """The temporary lies in the target's own folder (one filesystem, so the rename is atomic,
    never a copy) under a hidden name, so a glob for the outputs never sees half a file."""
    seen = []
    real_replace = os.replace

    def replace(src, dst, *args, **kwargs):
        seen.append((os.path.dirname(src), os.path.basename(src), os.listdir(tmp_path)))
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    write_atomic(tmp_path / "table.csv", "a,b\n")
    ((folder, name, listing),) = seen
    assert folder == str(tmp_path)
    assert name.startswith(".table.csv.") and name.endswith(".tmp"), name
    assert listing == [name]


def test_write_atomic_can_refuse_to_replace(tmp_path):
    target = tmp_path / "kept.txt"
    write_atomic(target, "first")
    with pytest.raises(FileExistsError):
        write_atomic(target, "second", overwrite=False)
    assert target.read_text() == "first"
    write_atomic(target, "third")  # overwrite=True by default
    assert target.read_text() == "third"


def _recorded_fsyncs(monkeypatch):
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(os.fstat(fd)), real(fd))[1])
    return calls


def test_fsync_dir_flushes_a_folder_and_only_a_folder(tmp_path, monkeypatch):
    """O_DIRECTORY: a folder is opened and fsynced; a path that is not a folder is left
    alone (the open refuses it), as is a platform without the flag (the folder is then
    opened read-only, as Windows cannot)."""
    calls = _recorded_fsyncs(monkeypatch)
    atomic.fsync_dir(tmp_path)
    assert len(calls) == 1 and stat.S_ISDIR(calls[0].st_mode)
    a_file = tmp_path / "f"
    a_file.write_text("x")
    atomic.fsync_dir(a_file)
    assert len(calls) == 1  # not a folder: no fsync
    monkeypatch.delattr(os, "O_DIRECTORY", raising=False)
    atomic.fsync_dir(tmp_path)  # no flag: still opened read-only, and flushed
    assert len(calls) == 2 and stat.S_ISDIR(calls[1].st_mode)


# --- killed writes leave temporaries; the next write of the same target removes stale ones ----
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _age(path, seconds: float) -> None:
    past = os.path.getmtime(path) - seconds
    os.utime(path, (past, past))


def test_a_killed_write_leaves_a_temporary_that_the_next_write_removes(tmp_path):
    """kill -9 mid-write (the writer loads the atomic module alone: it imports the standard
    library only)."""
    target = tmp_path / "model.pt"
    code = textwrap.dedent(
        f"""
        import importlib.util, os, signal
        spec = importlib.util.spec_from_file_location("io_", {atomic.__file__!r})
        io_ = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(io_)
        with io_.atomic_file({str(target)!r}) as f:
            f.write(b"half a model" * 1000)
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert proc.returncode == -9
    (left,) = tmp_path.iterdir()
    assert left.name.startswith(".model.pt.") and left.name.endswith(".tmp")
    write_atomic(target, b"a fresh one")  # within a minute: the dead writer's file stays
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([left.name, "model.pt"])
    _age(left, 120)
    write_atomic(target, b"the next one")
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]
    assert target.read_bytes() == b"the next one"


def test_only_stale_temporaries_of_the_same_target_are_removed(tmp_path):
    made = []

    def temp(name: str, pid, minutes: float, folder: bool = False):
        made.append(1)
        tag = f"{len(made):012x}"
        p = tmp_path / (f".{name}.{pid}-{tag}.tmp" if pid else f".{name}.{tag}.tmp")
        if folder:
            p.mkdir()
            (p / "demo_000.csv").write_text("t,x\n")
            _age(p / "demo_000.csv", 60 * minutes)
        else:
            p.write_bytes(b"x")
        _age(p, 60 * minutes)
        return p

    dead = _dead_pid()
    gone = [
        temp("out.csv", dead, 2),  # its writer is gone, a minute has passed
        temp("out.csv", None, 25 * 60),  # no writer named (an earlier release's), a day old
        temp("out.csv", os.getpid() + 10**7, 25 * 60),  # any writer, untouched for a day
    ]
    kept = [
        temp("out.csv", dead, 0.2),  # the writer may be on another machine: wait a minute
        temp("out.csv", os.getpid(), 30),  # a writer that is running (this one)
        temp("out.csv", None, 30),
        temp("other.csv", dead, 30),  # another target's
    ]
    (tmp_path / ".out.csv.notes.tmp").write_text("not a temporary of ours")
    write_atomic(tmp_path / "out.csv", "a,b\n")
    assert not any(p.exists() for p in gone)
    assert all(p.exists() for p in kept)
    assert (tmp_path / ".out.csv.notes.tmp").exists()

    from eaip_torch.atomic import atomic_dir  # a killed CSV or bag folder write: a folder

    stale_dir = temp("rec", dead, 2, folder=True)
    fresh_dir = temp("rec", dead, 0.2, folder=True)
    with atomic_dir(tmp_path / "rec", overwrite=False) as tmp:
        (tmp / "demo_000.csv").write_text("t,x\n")
    assert not stale_dir.exists() and fresh_dir.exists()


def test_a_running_writer_and_a_folder_still_being_written_keep_their_temporaries(tmp_path):
    """A temporary two minutes old whose writer is another process that still runs is kept
    (a child of the test's, and pid 1), and the probe leaves that process running (it sends
    no signal); a folder temporary whose own entry is two minutes old but holds a file
    written just now is kept (its age is its newest entry's); a dead writer's is removed,
    and remove_stale_temporaries returns it."""
    target = tmp_path / "out.csv"
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        alive = tmp_path / f".out.csv.{child.pid}-{1:012x}.tmp"
        alive.write_bytes(b"x")
        _age(alive, 120)
        folder = tmp_path / f".out.csv.{_dead_pid()}-{2:012x}.tmp"
        folder.mkdir()
        (folder / "demo_000.csv").write_text("t,x\n")  # written now
        _age(folder, 120)
        dead = tmp_path / f".out.csv.{_dead_pid()}-{3:012x}.tmp"
        dead.write_bytes(b"x")
        _age(dead, 120)
        # pid 1 always runs (a user may not signal it: a probe that cannot tell says running)
        init = tmp_path / f".out.csv.1-{4:012x}.tmp"
        init.write_bytes(b"x")
        _age(init, 120)
        assert atomic.remove_stale_temporaries(target) == [dead]
        assert alive.exists() and folder.exists() and init.exists() and not dead.exists()
        # still running half a second later: the probe did not signal it (a signal's death
        # is not immediate, so poll() alone could not tell)
        with pytest.raises(subprocess.TimeoutExpired):
            child.wait(timeout=0.5)
    finally:
        child.kill()
        child.wait()


def test_loading_a_folder_says_it_is_a_folder(tmp_path):
    import eaip_torch as ep

    with pytest.raises(IsADirectoryError, match=rf"model file {tmp_path} is a folder"):
        ep.InteractionPrimitive.load(tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ep.InteractionPrimitive.load(tmp_path / "model.pt")


def test_writing_to_a_folder_says_it_is_a_folder_and_writes_nothing(tmp_path):
    """A target that is a folder (``model.save("outputs/")``) is refused naming the folder,
    before any temporary is written (the rename used to fail after the whole write, naming the
    temporary), and the folder is left as it was."""
    import eaip_torch as ep
    from eaip_torch.data import make_toy_data

    (tmp_path / "inside.txt").write_text("kept")
    with pytest.raises(IsADirectoryError, match=rf"{tmp_path} is a folder: give the path"):
        write_atomic(tmp_path, b"data")
    d = make_toy_data(n_train_per_object=3, n_test_per_object=1, length=60, seed=1)
    m = ep.InteractionPrimitive([0], noise_var=0.01).fit(d.train)
    with pytest.raises(IsADirectoryError, match="is a folder"):
        m.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inside.txt"]
    m.save(tmp_path / "model.pt")  # a file inside it is written
    assert (tmp_path / "model.pt").stat().st_size > 0
