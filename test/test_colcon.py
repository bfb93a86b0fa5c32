"""colcon builds the package as on a ROS machine, into a temporary install space: the
executables land where `ros2 run robust_backend <name>` looks (lib/robust_backend/) and the
ament index marks the package. The source is copied first so no build/ install/ log/ land
in the checkout."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("colcon_core", reason="colcon is not installed (pip install colcon-common-extensions)")

from robust_backend.tools import live_run as H  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ("backend_node", "dataset_to_bag", "play_bag", "evaluate")
NOT_SOURCE = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "tmp", "__pycache__", "*.egg-info",
                                    ".pytest_cache", "demo_output", "bags", "*.mcap")


def _colcon() -> list:
    exe = Path(sys.executable).parent / "colcon"
    return [str(exe)] if exe.exists() else [shutil.which("colcon") or "colcon"]


@pytest.fixture(scope="module")
def install(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("colcon")
    src = tmp / "src" / "robust_backend"
    shutil.copytree(ROOT, src, ignore=NOT_SOURCE)
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = subprocess.run(_colcon() + ["--log-base", str(tmp / "log"), "build", "--base-paths", str(src),
                                       "--build-base", str(tmp / "build"), "--install-base", str(tmp / "install"),
                                       "--event-handlers", "console_direct-"],
                          cwd=tmp, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "1 package finished" in proc.stdout + proc.stderr
    return tmp / "install"


def test_executables_where_ros2_run_finds_them(install):
    lib = install / "robust_backend" / "lib" / "robust_backend"
    for name in EXECUTABLES:
        exe = lib / name
        assert exe.is_file(), f"{exe} missing; lib has {sorted(p.name for p in lib.iterdir()) if lib.exists() else []}"
        assert os.access(exe, os.X_OK), f"{exe} is not executable"


def test_ament_index_marker_and_share_files(install):
    share = install / "robust_backend" / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "robust_backend").is_file()
    assert (share / "robust_backend" / "package.xml").is_file()
    assert (share / "robust_backend" / "config" / "backend.yaml").is_file()


def _site_packages(install: Path) -> Path:
    found = sorted((install / "robust_backend" / "lib").glob("python3*/site-packages"))
    assert found, "no site-packages in the install space"
    return found[0]


def test_installed_backend_node_runs_from_the_install_space(install, tmp_path):
    """The installed script imports the installed package and refuses a bad mode cleanly."""
    site = _site_packages(install)
    env = H.ros_env(H.private_domain())
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    where = subprocess.run([sys.executable, "-c", "import robust_backend, msg_adapters; "
                            "print(robust_backend.__file__); print(msg_adapters.__file__)"],
                           env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(site)) for line in where.stdout.split()), where.stdout
    exe = install / "robust_backend" / "lib" / "robust_backend" / "backend_node"
    params = install / "robust_backend" / "share" / "robust_backend" / "config" / "backend.yaml"
    proc = subprocess.run([str(exe), "--ros-args", "--params-file", str(params), "-p", "mode:=nonsense"],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out
    assert "bad configuration" in out and "mode" in out and "Traceback" not in out, out
