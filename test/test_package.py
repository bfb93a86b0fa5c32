"""package.xml must parse with catkin_pkg: an invalid one makes colcon treat us as plain Python."""
from pathlib import Path

from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parents[1]


def test_package_xml_is_valid_format_3():
    pkg = parse_package(str(ROOT / "package.xml"))
    assert pkg.name == "robust_backend"
    assert pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    exec_deps = {d.name for d in pkg.exec_depends}
    for dep in ("rclpy", "nav_msgs", "geometry_msgs", "visualization_msgs", "diagnostic_msgs",
                "std_msgs", "std_srvs", "python3-numpy"):
        assert dep in exec_deps, dep


def test_setup_cfg_installs_scripts_where_ros2_run_looks():
    text = (ROOT / "setup.cfg").read_text()
    assert "$base/lib/robust_backend" in text
    assert (ROOT / "resource" / "robust_backend").exists()
