"""The package built the way ROS users build it: ``colcon build`` in a fresh workspace, then run from install/.

The workspace holds a copy of only the files a release ships (package.xml, setup.py, setup.cfg, resource/,
psmnet_core/, psmnet_ros/, launch/, config/), so nothing is written into the repository. The installed tree
is used through the environment ``source install/setup.bash`` sets, and executables are found where
``ros2 run`` looks for them (``<package prefix>/lib/psmnet_ros/``). Needs colcon (requirements-test.txt);
without it the build tests skip, the package.xml checks still run.
"""
from __future__ import annotations

import ast
import importlib.util
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Dict, List, Set

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "psmnet_ros"
SHIPPED = ("package.xml", "setup.py", "setup.cfg", "resource", "psmnet_core", "psmnet_ros", "launch", "config")
# the contract of the project: every console script setup.py declares
CONSOLE_SCRIPTS = ("psmnet-demo", "psmnet-synth", "psmnet-infer", "psmnet-train", "psmnet-eval",
                   "psmnet-replay", "psmnet-export", "psmnet-floorplan", "psmnet-adapt", "psmnet_node",
                   "psmnet_floorplan_node")
NODES = ("psmnet_node", "psmnet_floorplan_node")
ARGPARSE_SCRIPTS = tuple(s for s in CONSOLE_SCRIPTS if s not in NODES)  # the nodes take ROS arguments only
ROS_DEPENDS = {"rclpy", "sensor_msgs", "geometry_msgs", "visualization_msgs", "diagnostic_msgs", "std_msgs"}
# third-party Python modules -> their rosdep key in package.xml, or None: pip only (no standard rosdep key)
PYTHON_DEPS = {"numpy": "python3-numpy", "cv2": "python3-opencv", "shapely": "python3-shapely",
               "yaml": "python3-yaml", "tqdm": "python3-tqdm", "torch": None, "rosbags": None,
               "onnx": None, "onnxruntime": None, "gtsam": None}  # None: no standard rosdep key, installed with pip
OWN_MODULES = {"psmnet_core", "psmnet_ros"}


# --------------------------------------------------------------------------- package.xml (no colcon needed)
def _manifest() -> ET.Element:
    return ET.parse(REPO / "package.xml").getroot()


def _declared(root: ET.Element, *tags: str) -> Set[str]:
    return {(e.text or "").strip() for tag in tags for e in root.findall(tag)}


def test_the_script_list_is_setup_pys():
    declared = set(re.findall(r'"([\w-]+) = [\w.]+:\w+"', (REPO / "setup.py").read_text()))
    assert declared == set(CONSOLE_SCRIPTS), f"setup.py declares {sorted(declared)}"


def test_package_xml_is_format3_ament_python():
    root = _manifest()
    assert root.tag == "package" and root.get("format") == "3", "package.xml must be <package format=\"3\">"
    assert root.findtext("name") == PACKAGE
    assert root.findtext("export/build_type") == "ament_python"
    for tag in ("version", "description", "license"):
        assert (root.findtext(tag) or "").strip(), f"package.xml: <{tag}> is required and empty"
    maintainer = root.find("maintainer")
    assert maintainer is not None and maintainer.get("email") and (maintainer.text or "").strip()
    setup_py = (REPO / "setup.py").read_text()
    assert f'version="{root.findtext("version")}"' in setup_py, "package.xml and setup.py versions differ"
    missing = ROS_DEPENDS - _declared(root, "depend")
    assert not missing, f"package.xml lacks <depend> for {sorted(missing)}"
    for key in ("python3-numpy", "python3-opencv", "python3-shapely"):
        assert key in _declared(root, "depend", "exec_depend"), f"package.xml lacks <exec_depend>{key}"


def test_package_xml_passes_catkin_pkg_validation():
    """catkin_pkg is the parser colcon and rosdep use; it rejects what the format 3 schema forbids."""
    catkin_package = pytest.importorskip("catkin_pkg.package", reason="catkin_pkg comes with colcon-ros")
    pkg = catkin_package.parse_package(str(REPO / "package.xml"))  # raises InvalidPackage with the reason
    pkg.validate()
    assert pkg.package_format == 3 and pkg.name == PACKAGE


def _imported_and_named_packages(paths: List[Path]) -> Dict[str, str]:
    """Top-level modules imported (anywhere, lazily too) and ROS packages named as 'pkg/msg/Type' strings."""
    found: Dict[str, str] = {}
    for path in paths:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names: List[str] = []
            if isinstance(node, ast.Import):
                names = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module.split(".")[0]]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                parts = node.value.split("/")
                if len(parts) == 3 and parts[1] in ("msg", "srv", "action") and parts[0].isidentifier():
                    names = [parts[0]]
            for name in names:
                found.setdefault(name, str(path.relative_to(REPO)))
    return found


def test_package_xml_declares_every_dependency_the_code_uses():
    """What rosdep installs comes from package.xml: every ROS package the code imports or names is declared."""
    root = _manifest()
    declared = _declared(root, "depend", "exec_depend", "build_depend")
    sources = sorted((REPO / "psmnet_ros").rglob("*.py")) + sorted((REPO / "psmnet_core").rglob("*.py"))
    sources += sorted((REPO / "launch").glob("*.py"))
    problems = []
    for name, where in sorted(_imported_and_named_packages(sources).items()):
        if name in sys.stdlib_module_names or name in OWN_MODULES:
            continue
        if name in PYTHON_DEPS:
            key = PYTHON_DEPS[name]
            if key is not None and key not in declared:
                problems.append(f"{name} (used in {where}) needs <exec_depend>{key}</exec_depend>")
        elif name not in declared:
            problems.append(f"{name} (used in {where}) is not declared in package.xml (nor a known pip dependency)")
    assert not problems, "\n".join(problems)


# --------------------------------------------------------------------------- colcon build
def _colcon_missing() -> str:
    for module, dist in (("colcon_core", "colcon-common-extensions"), ("colcon_ros", "colcon-common-extensions"),
                         ("ament_package", "ros-ament-package")):
        if importlib.util.find_spec(module) is None:
            return f"{dist} is not installed (pip install -r requirements-test.txt)"
    if shutil.which("bash") is None:
        return "bash is needed to source install/setup.bash"
    return ""


class Workspace:
    def __init__(self, root: Path, env: Dict[str, str], build_seconds: float) -> None:
        self.root = root
        self.env = env  # the environment after `source install/setup.bash`
        self.build_seconds = build_seconds
        self.prefix = root / "install" / PACKAGE
        self.share = self.prefix / "share" / PACKAGE
        self.lib = self.prefix / "lib" / PACKAGE
        site = list((self.prefix / "lib").glob("python3*/site-packages"))
        assert len(site) == 1, f"expected one site-packages under {self.prefix / 'lib'}, found {site}"
        self.site = site[0]

    def python(self, code: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", code], env=self.env, cwd=self.root, capture_output=True,
                              text=True, timeout=timeout)


def _copy_sources(dest: Path) -> None:
    dest.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SHIPPED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        elif src.is_file():
            shutil.copy2(src, dest / name)


def _sourced_env(ws: Path, base: Dict[str, str]) -> Dict[str, str]:
    out = subprocess.run(["bash", "-c", "source install/setup.bash >/dev/null && env -0"], cwd=ws, env=base,
                         capture_output=True, timeout=60)
    assert out.returncode == 0, f"source install/setup.bash failed: {out.stderr.decode(errors='replace')}"
    env = {}
    for item in out.stdout.split(b"\0"):
        if b"=" in item:
            key, _, value = item.decode(errors="replace").partition("=")
            env[key] = value
    return env


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Workspace:
    reason = _colcon_missing()
    if reason:
        pytest.skip(reason)
    ws = tmp_path_factory.mktemp("ws")
    _copy_sources(ws / "src" / PACKAGE)
    env = dict(os.environ)
    env["COLCON_HOME"] = str(ws / ".colcon")  # ignore the user's colcon defaults (e.g. --symlink-install)
    env["ROS_LOG_DIR"] = str(ws / "ros_log")
    env["ROS_DOMAIN_ID"] = str(170 + os.getpid() % 60)  # a domain of its own: parallel runs never meet
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    # colcon run by this interpreter, so the installed scripts' shebang is the Python that has torch and rclpy
    colcon = [sys.executable, "-c", "import sys; from colcon_core.command import main; sys.exit(main())"]
    t0 = time.monotonic()
    build = subprocess.run(colcon + ["build", "--base-paths", "src"], cwd=ws, env=env, capture_output=True,
                           text=True, timeout=300)
    seconds = time.monotonic() - t0
    if build.returncode != 0:
        logs = sorted((ws / "log").glob("latest_build/*/stdout_stderr.log"))
        detail = "\n".join(p.read_text()[-3000:] for p in logs)
        pytest.fail(f"colcon build failed ({build.returncode}):\n{build.stdout[-2000:]}\n{build.stderr[-2000:]}\n"
                    f"{detail}")
    return Workspace(ws, _sourced_env(ws, env), seconds)


def test_colcon_build_installs_the_ament_layout(workspace):
    ws = workspace
    marker = ws.root / "install" / PACKAGE / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    assert marker.is_file(), "the ament index marker is missing: `ros2 run`/`ros2 launch` cannot find the package"
    assert (ws.share / "package.xml").read_bytes() == (REPO / "package.xml").read_bytes()
    for folder in ("launch", "config"):
        shipped = sorted(p.name for p in (REPO / folder).glob("*") if p.is_file()) if (REPO / folder).is_dir() else []
        installed = sorted(p.name for p in (ws.share / folder).glob("*")) if (ws.share / folder).is_dir() else []
        assert installed == shipped, f"share/{PACKAGE}/{folder}: installed {installed}, shipped {shipped}"
    for pattern in ("configs/*.yaml", "weights/*.pt"):  # package_data
        shipped = sorted(p.name for p in (REPO / "psmnet_core").glob(pattern))
        installed = sorted(p.name for p in (ws.site / "psmnet_core").glob(pattern))
        assert installed == shipped, f"psmnet_core/{pattern}: installed {installed}, shipped {shipped}"
    assert sorted((REPO / "psmnet_core").glob("configs/*.yaml")), "psmnet_core/configs/*.yaml: none shipped"
    assert ws.env.get("AMENT_PREFIX_PATH", "").split(os.pathsep)[0] == str(ws.prefix)
    assert str(ws.site) in ws.env.get("PYTHONPATH", "").split(os.pathsep)


def test_installed_python_packages_are_the_ones_imported(workspace):
    """With the sourced environment the code comes from install/, not from the source tree or the venv."""
    code = ("import json, psmnet_core, psmnet_ros\n"
            "from ament_index_python.packages import get_package_prefix, get_package_share_directory\n"
            "print(json.dumps([psmnet_core.__file__, psmnet_ros.__file__, get_package_prefix('psmnet_ros'),\n"
            "                  get_package_share_directory('psmnet_ros')]))")
    out = workspace.python(code)
    assert out.returncode == 0, out.stderr
    import json

    core, ros, prefix, share = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(core).is_relative_to(workspace.site) and Path(ros).is_relative_to(workspace.site), (core, ros)
    assert Path(prefix) == workspace.prefix and Path(share) == workspace.share


def test_console_scripts_are_where_ros2_run_looks(workspace):
    installed = sorted(p.name for p in workspace.lib.iterdir()) if workspace.lib.is_dir() else []
    for script in CONSOLE_SCRIPTS:
        path = workspace.lib / script
        assert path.is_file() and os.access(path, os.X_OK), \
            f"{script} not installed in {workspace.lib} (setup.cfg install_scripts?): {installed}"
        first = path.read_text().splitlines()[0]
        assert first == f"#!{sys.executable}" or Path(first[2:]).resolve() == Path(sys.executable).resolve(), first


def test_launch_file_starts_an_installed_executable(workspace):
    """The launch file needs launch_ros (a full ROS install) to run; here: it parses and names what is installed."""
    launch_files = sorted(workspace.share.glob("launch/*.launch.py"))
    if not launch_files:
        pytest.skip("no launch file shipped")
    for path in launch_files:
        nodes = [{kw.arg: kw.value.value for kw in call.keywords if isinstance(kw.value, ast.Constant)}
                 for call in ast.walk(ast.parse(path.read_text()))
                 if isinstance(call, ast.Call) and getattr(call.func, "id", getattr(call.func, "attr", "")) == "Node"]
        assert nodes, f"{path.name}: no launch_ros Node(...)"
        for node in nodes:
            assert node.get("package") == PACKAGE, f"{path.name}: Node package {node.get('package')!r}"
            assert (workspace.lib / str(node.get("executable"))).is_file(), \
                f"{path.name}: executable {node.get('executable')!r} is not in {workspace.lib}"
        assert "generate_launch_description" in path.read_text()
    assert (workspace.share / "config" / "psmnet_params.yaml").is_file()


@pytest.mark.parametrize("script", ARGPARSE_SCRIPTS)
def test_installed_cli_help(workspace, script):
    out = subprocess.run([str(workspace.lib / script), "--help"], env=workspace.env, cwd=workspace.root,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"{script} --help exited {out.returncode}:\n{out.stderr[-2000:]}"
    assert out.stdout.startswith(f"usage: {script}"), out.stdout[:300]


def test_installed_node_exits_1_naming_a_missing_checkpoint(workspace, tmp_path):
    missing = tmp_path / "no_such_model.pt"
    out = subprocess.run([str(workspace.lib / "psmnet_node"), "--ros-args", "-p", f"checkpoint:={missing}"],
                         env=workspace.env, cwd=workspace.root, capture_output=True, text=True, timeout=60)
    text = out.stdout + out.stderr
    assert out.returncode == 1, f"psmnet_node exited {out.returncode}:\n{text[-2000:]}"
    assert "could not load the model" in text and str(missing) in text, text[-2000:]


def _tiny_checkpoint(path: Path) -> Path:
    torch = pytest.importorskip("torch")
    from psmnet_core.checkpoint import save_checkpoint
    from psmnet_core.model import PSMNet, PSMNetConfig

    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny()
    save_checkpoint(path, cfg.to_dict(), PSMNet(cfg).state_dict(), {"note": "randomly initialised, for tests"})
    return path


def test_installed_node_runs_with_the_installed_params_file_and_stops_on_sigint(workspace, tmp_path):
    """As `ros2 run psmnet_ros psmnet_node --ros-args --params-file ...` would: configure, activate, Ctrl-C."""
    ckpt = _tiny_checkpoint(tmp_path / "tiny_random.pt")
    params = workspace.share / "config" / "psmnet_params.yaml"
    cmd = [str(workspace.lib / "psmnet_node"), "--ros-args", "--params-file", str(params),
           "-p", f"checkpoint:={ckpt}", "-r", "__ns:=/colcon_test"]
    proc = subprocess.Popen(cmd, env=workspace.env, cwd=workspace.root, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: List[str] = []
    active = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "active: subscribed to" in line:
                active.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        end = time.monotonic() + 60.0
        while not active.wait(0.1):
            assert proc.poll() is None, f"psmnet_node exited {proc.returncode} before activating:\n{''.join(lines)}"
            assert time.monotonic() < end, f"psmnet_node not active after 60 s:\n{''.join(lines)}"
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    reader.join(5)
    text = "".join(lines)
    assert rc == 0, f"psmnet_node exited {rc} on SIGINT:\n{text}"
    assert f"configured: model {ckpt} on cpu" in text, text
    assert "/colcon_test/anchor/image, /colcon_test/secondary/image, /colcon_test/pose_guess" in text, text
    assert "Traceback" not in text, text
