"""The executables as `ros2 run` starts them: separate processes, `--params-file` read by
rcl's parser, un-namespaced and under ``-r __ns:=/m545``, no OPENBLAS_NUM_THREADS in the
environment; signals (SIGINT inherited as ignored, SIGTERM), --help, bad values, and the
built-in defaults chain (m545_sim + deepc_controller with only hankel_file).

Each group of processes gets a ROS domain of its own (and the test process a context in it),
so the groups run at the same time without seeing each other.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from deepc_ros.core.channels import JOINT_NAMES
from deepc_ros.profiles import default_values, read_profile

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
NS = "/m545"
#: Arguments of the artifacts the tests use (build_hankel from the sample bags).
ARTIFACTS = {
    "a2": ["bags/m545_2dof", "--t-ini", "10", "--n", "20"],
    "a2_20": ["bags/m545_2dof", "--t-ini", "20", "--n", "20"],
    "a4": ["bags/m545_4dof", "--t-ini", "10", "--n", "20",
           "--inputs", "boom,dipper,telescope,shovel"],
}  # fmt: skip
# two windows: with one, the recommended profile does not track these data (docs/results)
COMMON_BUILD = ["--auto-windows", "2", "--ref-center", "5.5", "0.5", "--ref-radius", "0.5",
                "--no-progress"]  # fmt: skip
#: params file -> (executable, node name, extra arguments, artifact)
FILES = {
    "m545_2dof.yaml": ("deepc_controller", "deepc_controller", ["-p", "autostart:=true"], "a2"),
    "m545_2dof_thesis.yaml": ("deepc_controller", "deepc_controller",
                              ["-p", "autostart:=true"], "a2"),
    "m545_2dof_noisy.yaml": ("deepc_controller", "deepc_controller",
                             ["-p", "autostart:=true"], "a2_20"),
    "m545_4dof.yaml": ("deepc_controller", "deepc_controller", ["-p", "autostart:=true"], "a4"),
    "sim.yaml": ("m545_sim", "m545_sim", [], None),
    "excitation.yaml": ("excitation", "excitation", [], None),
    "data_collector.yaml": ("data_collector", "data_collector", [], None),
}  # fmt: skip


def domain(k: int) -> int:
    """A ROS domain for group k: 141..200 (conftest's allocation)."""
    return 141 + (os.getpid() * 7 + k) % 60


def ros2_run_env(domain_id: int) -> dict:
    """The environment `ros2 run` gives a node: no BLAS thread settings."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}  # fmt: skip
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return env


class Proc:
    """An executable in a subprocess; its output goes to a file (no pipe to fill up)."""

    def __init__(self, log_dir: Path, name: str, args, domain_id: int, *, cwd=None,
                 ignore_sigint: bool = False):  # fmt: skip
        self.name = name
        self.log = log_dir / f"{name}-{len(list(log_dir.glob(name + '-*')))}.log"
        self._file = self.log.open("w")

        def preexec():  # as a shell's `&` leaves it
            if ignore_sigint:
                signal.signal(signal.SIGINT, signal.SIG_IGN)

        self.popen = subprocess.Popen(
            [str(BIN / name), *args], stdout=self._file, stderr=subprocess.STDOUT,
            cwd=cwd or log_dir, env=ros2_run_env(domain_id), preexec_fn=preexec,
        )  # fmt: skip

    def output(self) -> str:
        if not self._file.closed:
            self._file.flush()
        return self.log.read_text()

    def stop(self, sig=signal.SIGINT, timeout=20.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(timeout=timeout)
        finally:
            self.kill()

    def kill(self):
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(timeout=10)
        self._file.close()


class Probe:
    """The test's node in one domain: subscriptions that collect, parameter clients."""

    def __init__(self, domain_id: int):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node(f"probe_{domain_id}", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.got: dict[str, list] = {}

    def collect(self, msg_type, topic: str, qos=100) -> list:
        box = self.got.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, box.append, qos)
        return box

    def spin_until(self, predicate, timeout: float, what: str = "") -> None:
        end = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < end, f"timed out waiting for {what}"
            self.ex.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            self.ex.spin_once(timeout_sec=0.01)
            if time.monotonic() >= end:
                return

    def parameters(self, node: str, names=None, timeout: float = 30.0) -> dict:
        """{name: value} of a remote node (all of its parameters when names is None)."""
        client = AsyncParameterClient(self.node, node)
        assert client.wait_for_services(timeout_sec=timeout), f"{node}: no parameter services"
        if names is None:
            fut = client.list_parameters()
            self.spin_until(fut.done, timeout, f"{node} list_parameters")
            names = list(fut.result().result.names)
        fut = client.get_parameters(list(names))
        self.spin_until(fut.done, timeout, f"{node} get_parameters")
        values = fut.result().values
        return {n: Parameter.from_parameter_msg(_msg(n, v)).value
                for n, v in zip(names, values, strict=True)}  # fmt: skip

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _msg(name, value):
    from rcl_interfaces.msg import Parameter as ParameterMsg

    return ParameterMsg(name=name, value=value)


def same(a, b) -> bool:
    if isinstance(a, (list, tuple)) or hasattr(a, "tolist"):
        return list(a) == list(b or [])
    return a == b


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("executables")


@pytest.fixture(scope="module")
def artifacts(logs) -> dict:
    """The test artifacts, built from the sample bags by build_hankel (in parallel)."""
    procs, out = [], {}
    for key, args in ARTIFACTS.items():
        out[key] = logs / f"{key}.npz"
        cmd = [str(BIN / "build_hankel"), *args, *COMMON_BUILD, "--out", str(out[key])]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))  # fmt: skip
    for p in procs:
        text, _ = p.communicate(timeout=120)
        assert p.returncode == 0, text
    return out


@pytest.fixture(scope="module")
def launched(logs, artifacts):
    """Every params file started both ways at once, each file in its own domain, with SIGINT
    ignored as a shell's `&` leaves it (the tests stop them with SIGINT or SIGTERM)."""
    groups = {}
    try:
        for k, (fname, (exe, node, extra, art)) in enumerate(FILES.items()):
            d = domain(k)
            args = ["--ros-args", "--params-file", str(ROOT / "config" / fname), *extra]
            if art:
                args += ["-p", f"hankel_file:={artifacts[art]}"]
            procs = {}
            for ns in ("/", NS):
                a = list(args)
                if exe == "data_collector":
                    a += ["-p", f"output:={logs / ('bag_' + fname + ns.replace('/', '_'))}"]
                if ns != "/":
                    a += ["-r", f"__ns:={ns}"]
                procs[ns] = Proc(logs, exe, a, d, ignore_sigint=True)
            groups[fname] = {"procs": procs, "probe": Probe(d), "node": node}
        yield groups
    finally:
        for g in groups.values():
            for p in g["procs"].values():
                p.kill()
            g["probe"].close()


def topic(ns: str, name: str) -> str:
    return f"/{name}" if ns == "/" else f"{ns}/{name}"


def fqn(ns: str, node: str) -> str:
    return topic(ns, node)


def check_parameters(group, fname):
    """Under both namespaces the node runs with the file's values (the file was not silently
    ignored), and every declared parameter has a value (GetParameters = ros2 param dump)."""
    probe = group["probe"]
    for ns in ("/", NS):
        want = read_profile(ROOT / "config" / fname, node=group["node"], namespace=ns)
        assert want, f"{fname} gives node {group['node']} in {ns} no values"
        have = probe.parameters(fqn(ns, group["node"]))
        unset = [n for n, v in have.items() if v is None]
        assert not unset, f"{fqn(ns, group['node'])}: no value for {unset}"
        for name, value in want.items():
            if name in ("output", "autostart", "hankel_file"):  # set with -p
                continue
            assert same(have[name], value), (ns, name, have[name], value)


@pytest.mark.parametrize("fname", [f for f in FILES if f.startswith("m545_")])
def test_controller_profile_starts_with_its_values_both_ways(launched, fname):
    group = launched[fname]
    probe = group["probe"]
    cmds = {ns: probe.collect(JointState, topic(ns, "joint_velocity_commands"))
            for ns in ("/", NS)}  # fmt: skip
    diags = probe.collect(DiagnosticArray, "/diagnostics")
    probe.spin_until(lambda: all(len(c) >= 3 for c in cmds.values()), 60.0,
                     f"{fname}: commands from both controllers")  # fmt: skip
    check_parameters(group, fname)
    for c in cmds.values():
        assert all(np.all(np.asarray(m.velocity) == 0.0) for m in c)  # no measurement yet
        assert len(c[-1].name) == (4 if "4dof" in fname else 2)
    names = {d.status[0].name for d in diags}
    assert {"/deepc_controller: DeePC loop", "/m545/deepc_controller: DeePC loop"} <= names
    for proc in group["procs"].values():
        log = proc.output()
        assert "configured:" in log and "active: DeePC at 20 Hz" in log, log
        # the library bounds its BLAS threads itself (no OPENBLAS_NUM_THREADS here)
        blas = re.search(r"BLAS ([^,]*thread\(s\)(, \w+ \d+ thread\(s\))*)", log).group(1)
        assert set(re.findall(r"(\d+) thread", blas)) == {"1"}, blas
        assert proc.stop(signal.SIGTERM) == 0, proc.output()


def test_sim_params_file_both_ways(launched):
    group = launched["sim.yaml"]
    probe = group["probe"]
    js = {ns: probe.collect(JointState, topic(ns, "joint_states")) for ns in ("/", NS)}
    probe.spin_until(lambda: all(len(v) >= 3 for v in js.values()), 60.0, "joint_states")
    check_parameters(group, "sim.yaml")
    for v in js.values():
        assert list(v[-1].name) == list(JOINT_NAMES)
    for proc in group["procs"].values():  # SIGINT although inherited ignored
        assert proc.stop(signal.SIGINT) == 0, proc.output()


def test_excitation_params_file_both_ways(launched):
    group = launched["excitation.yaml"]
    probe = group["probe"]
    cmds = {ns: probe.collect(JointState, topic(ns, "joint_velocity_commands"))
            for ns in ("/", NS)}  # fmt: skip
    pubs = [probe.node.create_publisher(JointState, topic(ns, "joint_states"), 10)
            for ns in ("/", NS)]  # fmt: skip
    state = JointState(name=list(JOINT_NAMES), position=[0.75, 0.03, 0.8, 0.0])

    def fed():
        for p in pubs:
            p.publish(state)
        return all(len(c) >= 5 for c in cmds.values())

    def moving():
        fed()
        return all(c and np.any(np.asarray(c[-1].velocity) != 0.0) for c in cmds.values())

    probe.spin_until(moving, 60.0, "excitation commands")
    check_parameters(group, "excitation.yaml")
    for proc in group["procs"].values():  # SIGINT although inherited ignored
        assert proc.stop(signal.SIGINT) == 0, proc.output()
    probe.spin_for(0.5)
    for c in cmds.values():
        assert list(c[-1].name) == ["boom", "dipper"]
        assert list(c[-1].velocity) == [0.0, 0.0]  # the last command is zero


def test_data_collector_params_file_both_ways(launched, logs):
    group = launched["data_collector.yaml"]
    probe = group["probe"]
    pubs = {ns: probe.node.create_publisher(JointState, topic(ns, "joint_states"), 10)
            for ns in ("/", NS)}  # fmt: skip
    state = JointState(name=list(JOINT_NAMES), position=[0.75, 0.03, 0.8, 0.0])
    logs_of = {ns: p for ns, p in group["procs"].items()}

    def recording():
        for p in pubs.values():
            p.publish(state)
        return all("recording " + topic(ns, "joint_states") in logs_of[ns].output()
                   for ns in pubs)  # fmt: skip

    probe.spin_until(recording, 60.0, "the collectors to subscribe joint_states")
    check_parameters(group, "data_collector.yaml")
    for _ in range(10):
        for p in pubs.values():
            p.publish(state)
        probe.spin_for(0.05)
    for ns, proc in group["procs"].items():  # SIGINT although inherited ignored
        assert proc.stop(signal.SIGINT) == 0, proc.output()
        bag = logs / ("bag_data_collector.yaml" + ns.replace("/", "_"))
        assert (bag / "metadata.yaml").is_file(), proc.output()
        assert f"{topic(ns, 'joint_states')} " in proc.output()  # the closing counts


# ------------------------------------------------------------------- default chain
@pytest.mark.slow
def test_built_in_defaults_track_with_only_hankel_file(logs, artifacts):
    """m545_sim (real time) and deepc_controller with only hankel_file (+ autostart and sim
    time) as separate processes: the recommended profile tracks its circle; SIGINT, inherited
    as ignored, ends it with a zero command."""
    d = domain(21)
    probe = Probe(d)
    procs = {}
    duration = 15.0  # sim seconds: the 5 s lead-in and half a lap
    try:
        procs["sim"] = Proc(logs, "m545_sim", [], d)  # real time, as on the machine
        procs["ctrl"] = Proc(logs, "deepc_controller", [
            "--ros-args", "-p", f"hankel_file:={artifacts['a2']}", "-p", "autostart:=true",
            "-p", "use_sim_time:=true"], d, ignore_sigint=True)  # fmt: skip
        cmds = probe.collect(JointState, "/joint_velocity_commands")
        clock = probe.collect(ClockMsg, "/clock", 10)
        diags = probe.collect(DiagnosticArray, "/diagnostics")

        def t(msg):
            return msg.clock.sec + 1e-9 * msg.clock.nanosec

        probe.spin_until(lambda: clock and t(clock[-1]) >= duration, 240.0, "the run")
        code = procs["ctrl"].stop(signal.SIGINT)
        out = procs["ctrl"].output()
        assert code == 0, out
        probe.spin_for(0.5)
        np.testing.assert_array_equal(cmds[-1].velocity, [0.0, 0.0])
        m = re.search(r"run: c_prec ([\d.]+) m, e_max ([\d.]+) m", out)
        c_prec, e_max = float(m.group(1)), float(m.group(2))
        print(f"\ndefaults chain: c_prec {c_prec:.4f} m, e_max {e_max:.4f} m")
        assert c_prec < 0.05 and e_max < 0.3, out
        modes = [dict((kv.key, kv.value) for kv in a.status[0].values).get("mode")
                 for a in diags]  # fmt: skip
        # DeePC ran (not a chain stuck filling or stopped); how large its share stays when
        # the processes are starved by other load is bench_realtime's measure, not a test's
        assert modes.count("deepc") > 0.25 * duration / 0.05, modes
    finally:
        for p in procs.values():
            p.kill()
        probe.close()


# --------------------------------------------------------------- --help, bad values
def test_help_prints_usage_and_exits_0_without_starting_anything(tmp_path):
    names = ["m545_sim", "data_collector", "excitation", "deepc_controller", "build_hankel",
             "deepc_demo", "deepc_tune"]  # fmt: skip
    words = {"m545_sim": "lockstep", "data_collector": "output", "excitation": "duration",
             "deepc_controller": "hankel_file"}  # fmt: skip
    procs = {n: subprocess.Popen([str(BIN / n), "--help"], cwd=tmp_path, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 env=ros2_run_env(domain(22)))
             for n in names}  # fmt: skip
    outs = {}
    for name, p in procs.items():
        outs[name], err = p.communicate(timeout=120)
        assert p.returncode == 0, (name, err)
        assert outs[name].startswith("usage:") and "Traceback" not in err, (name, err)
        if name in words:
            assert f"  {words[name]} (" in outs[name], outs[name]
    # the controller's defaults are the recommended profile's
    lambda_g = default_values()["lambda_g"]
    assert f"  lambda_g (double, {lambda_g}): " in outs["deepc_controller"]
    assert '  problem (string, configure, "quadratic"): ' in outs["deepc_controller"]
    assert list(tmp_path.iterdir()) == []  # no bag, no file


@pytest.mark.parametrize(
    ("exe", "args", "word"),
    [
        ("deepc_controller", ["-p", "lambda_g:=-1.0"], "lambda_g"),
        ("deepc_controller", ["-p", "reference.radius:=abc"], "reference.radius"),
        ("deepc_controller", ["-p", "u_max:=[10.0]", "-p", "autostart:=true",
                              "-p", "hankel_file:=A2"], "u_max"),
        ("excitation", ["-p", "rate:=-1.0"], "rate"),
        ("m545_sim", ["-p", "real_time_factor:=-2.0"], "real_time_factor"),
    ],
)  # fmt: skip
def test_bad_values_give_one_line_and_exit_1(tmp_path, artifacts, exe, args, word):
    args = [a.replace("A2", str(artifacts["a2"])) for a in args]
    p = subprocess.run([str(BIN / exe), "--ros-args", *args], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=ros2_run_env(domain(23)))  # fmt: skip
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith(f"{exe}:") or "ERROR" in ln]
    assert len(lines) == 1 and word in lines[0], p.stderr
