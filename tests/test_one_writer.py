"""One writer per folder: a second train or make-dataset on a folder another rtd-edge
process is writing is refused at once, a killed writer leaves nothing stuck, and make-dataset's pool
workers die with it (rtd_edge.files.outputs.one_writer): two writers would mix their files in one folder."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import rtd_edge.cli
from rtd_edge.errors import InputError
from rtd_edge.files.outputs import one_writer

HOLD = textwrap.dedent("""
    import sys, time
    from rtd_edge.files.outputs import one_writer

    with one_writer(sys.argv[1], "folder"):
        print("held", flush=True)
        time.sleep(60)
""")


@pytest.fixture
def held(tmp_path):
    """A folder another process holds as its writer, and that process."""
    folder = tmp_path / "held"
    folder.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    yield folder, holder
    holder.kill()
    holder.wait()


def refused(capsys, *args) -> str:
    start = time.monotonic()
    code = rtd_edge.cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "another rtd-edge process is writing" in err[0], err
    assert time.monotonic() - start < 10   # at once, not after the work
    return err[0]


def test_a_second_train_on_a_run_folder_is_refused(capsys, held, toy_dataset):
    folder, _ = held
    refused(capsys, "train", "--data", toy_dataset, "--out", folder, "--recipe", "cpu", "--epochs", "1")
    assert list(folder.iterdir()) == []


def test_a_second_make_dataset_into_a_folder_is_refused(capsys, held):
    folder, _ = held
    refused(capsys, "make-dataset", "-o", folder, "--train", "2", "--workers", "1")
    assert list(folder.iterdir()) == []


def test_a_killed_writer_leaves_the_folder_free(held):
    folder, holder = held
    with pytest.raises(InputError, match="another rtd-edge process"):
        with one_writer(folder, "folder"):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with one_writer(folder, "folder"):   # the kernel released the dead holder's lock
        pass


def test_two_real_make_datasets_into_one_folder(tmp_path, capsys):
    out = tmp_path / "data"
    first = subprocess.Popen([sys.executable, "-m", "rtd_edge", "make-dataset", "-o", str(out), "--train", "200",
                              "--workers", "1", "--seed", "0"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not any((out / "train" / "meta").glob("*.json")):   # the first one is writing
            assert first.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        refused(capsys, "make-dataset", "-o", out, "--train", "20", "--workers", "1", "--seed", "1")
    finally:
        first.kill()
        first.wait()


def children_of(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_make_dataset_workers_die_with_a_killed_parent(tmp_path):
    out = tmp_path / "data"
    parent = subprocess.Popen([sys.executable, "-m", "rtd_edge", "make-dataset", "-o", str(out), "--train", "400",
                               "--workers", "2"], stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not any((out / "train" / "meta").glob("*.json")):   # the pool is at work
        assert parent.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    workers = children_of(parent.pid)
    assert workers
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    # Within a fraction of one sample's time: a worker left alone would finish its chunk (4 samples).
    time.sleep(0.3)
    assert not any(alive(pid) for pid in workers)
    samples = sorted((out / "train" / "meta").glob("*.json"))
    time.sleep(1.5)
    assert sorted((out / "train" / "meta").glob("*.json")) == samples   # nobody writes on
