"""``qdp collect``: bad output paths, signals to the main process with two workers (issue 17 §2)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from qdp.cli.main import main
from qdp.data.store import DemoStore


def _group(pgid):
    """Live (non-zombie) processes of a process group, from /proc."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(d))
    return out


@pytest.mark.parametrize("make", ["file", "folder_of_files", "under_a_file"])
def test_a_bad_out_gets_one_line_and_exit_2(make, tmp_path, capsys):
    if make == "file":
        out = tmp_path / "store.zarr"
        out.write_text("not a store")
    elif make == "folder_of_files":
        out = tmp_path / "results"
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
    else:
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "store.zarr"
    before = sorted(p.name for p in tmp_path.rglob("*"))
    code = main(["collect", "--furniture", "one_leg", "--episodes", "1", "--workers", "1", "--quiet",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("qdp collect: error: ") and str(out) in err, err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing created or touched


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)])
def test_a_signal_to_the_main_process_ends_the_workers_forkserver_and_tracker(sig, tmp_path):
    out = tmp_path / "sig.zarr"
    cmd = [sys.executable, "-m", "qdp.cli.main", "collect", "--furniture", "one_leg", "--randomness", "low",
           "--episodes", "4", "--workers", "2", "--quiet", "--out", str(out)]
    err = open(tmp_path / "stderr.txt", "w+")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.time() + 180
        while time.time() < deadline and len(_group(proc.pid)) < 5:  # main, tracker, forkserver, 2 workers
            time.sleep(0.2)
        assert len(_group(proc.pid)) >= 5, "the workers never started"
        time.sleep(0.5)
        os.kill(proc.pid, sig)  # the main process only, as a shell or a scheduler does
        code = proc.wait(timeout=60)
        deadline = time.time() + 15
        while time.time() < deadline and _group(proc.pid):
            time.sleep(0.1)
        left = _group(proc.pid)
    finally:
        for pid in _group(proc.pid):
            os.kill(pid, signal.SIGKILL)
    assert left == [], f"processes left behind: {left}"
    assert code == 128 + sig
    err.seek(0)
    msg = err.read()
    assert f"stopped by {signal.Signals(sig).name}" in msg and "resume" in msg and "Traceback" not in msg, msg
    DemoStore(out, check_chunks=True)  # whatever was committed is a valid store
