"""The ROS 2 package itself: manifest, executables, and a real colcon build."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = {
    "m545_sim",
    "data_collector",
    "excitation",
    "deepc_controller",
    "build_hankel",
    "deepc_tune",
    "deepc_demo",
}


def test_package_xml_is_valid_format_3_ament_python():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(ROOT / "package.xml"))  # raises on an invalid manifest
    assert pkg.name == "deepc_ros" and pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    deps = {d.name for d in pkg.exec_depends}
    for need in (
        "rclpy",
        "std_msgs",
        "sensor_msgs",
        "geometry_msgs",
        "nav_msgs",
        "diagnostic_msgs",
        "std_srvs",
        "lifecycle_msgs",
    ):
        assert need in deps, need
    assert "python3-pytest" in {d.name for d in pkg.test_depends}


def test_core_and_sim_never_import_rclpy():
    for sub in ("core", "sim"):
        for f in (ROOT / "deepc_ros" / sub).glob("*.py"):
            text = f.read_text()
            assert "import rclpy" not in text and "from rclpy" not in text, f


def test_executables_are_on_the_venv_path_and_answer_help():
    """`make` links the seven executables into the venv's bin/ (docs/design.md section 8)."""
    bindir = Path(sys.executable).parent
    missing = sorted(e for e in EXECUTABLES if not (bindir / e).exists())
    assert not missing, f"not in {bindir}: {missing}"
    for exe in ("build_hankel", "deepc_demo", "deepc_tune"):
        res = subprocess.run(
            [str(bindir / exe), "--help"], capture_output=True, text=True, timeout=60
        )
        assert res.returncode == 0 and "usage" in res.stdout, (exe, res.stderr)


@pytest.mark.slow
def test_colcon_build_installs_executables_config_and_ament_index(tmp_path):
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        pytest.fail("colcon is not installed in the venv (requirements-dev.txt)")
    env = dict(os.environ, COLCON_HOME=str(tmp_path / "colcon_home"))
    src = tmp_path / "src"
    shutil.copytree(
        ROOT,
        src / "deepc_ros",
        ignore=shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "demo_out*"),
    )
    res = subprocess.run(
        [
            str(colcon),
            "--log-base",
            str(tmp_path / "log"),
            "build",
            "--base-paths",
            str(src),
            "--build-base",
            str(tmp_path / "build"),
            "--install-base",
            str(tmp_path / "install"),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    inst = tmp_path / "install" / "deepc_ros"
    installed = {p.name for p in (inst / "lib" / "deepc_ros").iterdir()}
    assert EXECUTABLES <= installed
    assert (inst / "share" / "ament_index" / "resource_index" / "packages" / "deepc_ros").exists()
    assert (inst / "share" / "deepc_ros" / "package.xml").exists()
    yamls = {p.name for p in (inst / "share" / "deepc_ros" / "config").glob("*.yaml")}
    assert yamls == {p.name for p in (ROOT / "config").glob("*.yaml")}
