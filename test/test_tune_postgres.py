"""deepc_tune across machines on a real PostgreSQL server (pgserver's self-contained build).

Two separate `deepc_tune optuna` processes -- what two machines run -- share one study through
a postgresql+psycopg2 URL. The server listens on a unix socket only (no TCP address) and is
stopped, its data directory removed, whatever the test's outcome.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deepc_ros.profiles import read_profile

ROOT = Path(__file__).resolve().parents[1]
BAG_2DOF = ROOT / "bags" / "m545_2dof"
TIMEOUT = 240  # s per process: a bound for a loaded machine, not the expected time


def _postmaster_lines(pgdata: Path) -> list[str]:
    """postmaster.pid: pid, data dir, start time, port, socket dir, listen address, ..."""
    return (pgdata / "postmaster.pid").read_text().splitlines()


@pytest.fixture
def postgres(tmp_path):
    """(server pid, socket dir) of a fresh PostgreSQL server on a unix socket in tmp_path."""
    import pgserver  # pinned in requirements-dev.txt
    import psutil

    pgdata = tmp_path / "pgdata"
    try:
        srv = pgserver.get_server(pgdata, cleanup_mode="delete")
    except Exception as exc:  # noqa: BLE001 -- the test must fail, naming why
        log = pgdata / "log"
        tail = log.read_text()[-2000:] if log.exists() else "(no server log)"
        pytest.fail(f"pgserver could not start PostgreSQL in {pgdata}: {exc!r}\n{tail}")
    pid = srv.get_pid()
    try:
        yield pid, Path(srv.get_postmaster_info().socket_dir)
    finally:
        srv.cleanup()
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == "zombie"
        assert not pgdata.exists()


def _tune(out: Path, url: str, seed: int) -> subprocess.Popen:
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    cmd = [sys.executable, "-m", "deepc_ros.tools.tune", "optuna", "--bag", str(BAG_2DOF),
           "--duration", "3", "--trials", "1", "--t-ini", "10,15", "--seed", str(seed),
           "--storage", url, "--study", "shared", "--out", str(out), "--quiet"]  # fmt: skip
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


@pytest.mark.slow
def test_two_deepc_tune_processes_share_one_postgresql_study(tmp_path, postgres):
    import optuna  # pinned dependency: optuna==5.1.0
    import psutil

    from deepc_ros.experiment.tuning import best_trial

    pid, socket_dir = postgres
    lines = _postmaster_lines(tmp_path / "pgdata")
    assert lines[5].strip() == "", f"PostgreSQL listens on {lines[5]!r}: unix socket only"
    server = psutil.Process(pid)
    for p in [server, *server.children(recursive=True)]:
        assert p.net_connections(kind="inet") == [], "a server process has an inet socket"
    url = f"postgresql+psycopg2://postgres@/postgres?host={socket_dir}"

    outs = [tmp_path / "machine_a", tmp_path / "machine_b"]
    procs = [_tune(out, url, seed) for seed, out in enumerate(outs)]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=TIMEOUT)[0].decode(errors="replace"))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail(f"deepc_tune did not finish within {TIMEOUT} s")
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log

    study = optuna.load_study(study_name="shared", storage=url)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 2, [t.state for t in study.trials]
    # one trial from each process: the trial's pid is the deepc_tune process's own (--workers 1)
    assert sorted(t.user_attrs["pid"] for t in done) == sorted(p.pid for p in procs)
    best = best_trial(study)

    saw_all = 0
    for out in outs:
        doc = json.loads((out / "tune.json").read_text())
        seen = {t["number"] for t in doc["trials"] if t["value"] is not None}
        mine = best_trial(_Seen(study, seen))
        # best.yaml is the best trial this process saw, with this machine's artifact
        views = (doc["trials"], [(t.number, t.value, t.constraints) for t in study.trials])
        assert doc["best"]["trial"] == mine.number, views
        back = read_profile(out / "best.yaml")
        for key in ("t_ini", "n", "lambda_g", "lambda_y", "lambda_u", "lambda_a"):
            assert back[key] == mine.user_attrs["params"][key], key
        hankel = Path(back["hankel_file"])
        assert hankel.exists() and hankel.parent == out.resolve(), hankel
        if seen == {t.number for t in done}:  # finished last: the whole study
            saw_all += 1
            assert mine.number == best.number, views
            assert doc["best"]["metrics"]["c_prec"] == best.value, views
    assert saw_all >= 1, "no process read both trials back"


class _Seen:
    """The study as one process saw it: only the trials it listed in its tune.json."""

    def __init__(self, study, numbers):
        self.trials = [t for t in study.trials if t.number in numbers]
