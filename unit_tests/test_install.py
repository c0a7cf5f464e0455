"""pcnl-twin works wherever it is installed: the assets are package data, the cache is the user's.

The wheel test builds the wheel from a copy of the source tree, installs it into a fresh venv
that sees the project venv's dependencies but not its editable install, removes the copy, and
runs ``pcnl-twin rehearse`` from a folder that is not the repository, recording every file the
command opens (an audit hook started by a ``.pth`` file of the fresh venv).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

import assets

REPO = Path(__file__).resolve().parents[1]
SOURCE_COPY_IGNORED = (
    ".git",
    ".venv",
    "build",
    "dist",
    "out",
    ".cache",
    "*.egg-info",
    "__pycache__",
    ".hypothesis",
    ".pytest_cache",
    "*.so",
    "results",
)
#: Files under assets/ that only regenerate the shipped data; everything else there must be in the wheel.
ASSET_GENERATORS = {"demos/make_demos.py"}
#: A .pth line runs at start-up: it records the path of every file opened to $PCNL_TEST_OPEN_LOG.
OPEN_LOG_PTH = (
    'import os, sys; log = os.environ.get("PCNL_TEST_OPEN_LOG"); log and sys.addaudithook('
    '(lambda f: lambda event, args: event == "open" and isinstance(args[0], str) and f.write(args[0] + "\\n"))'
    '(open(log, "a", encoding="utf-8", buffering=1)))\n'
)
WHERE_FROM = """
import json, assets, haptics, ik, twin, twin.scene
try:
    import ik._ckernel as kernel
    kernel = kernel.__file__
except ImportError:
    kernel = None
print(json.dumps({"modules": [m.__file__ for m in (assets, haptics, ik, twin)], "assets": str(assets.path()),
                  "scene": str(twin.scene.DEFAULT_SCENE_PATH), "ckernel": kernel}))
"""


def test_the_cache_is_pcnl_cache_dir_when_set(monkeypatch, tmp_path):
    monkeypatch.setenv("PCNL_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert assets.cache_dir("fields") == tmp_path / "mine" / "fields"


def test_the_cache_follows_xdg_cache_home_then_the_home_folder(monkeypatch, tmp_path):
    monkeypatch.delenv("PCNL_CACHE_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert assets.cache_dir("fields") == tmp_path / "xdg" / "pcnl-twin" / "fields"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")  # the XDG rule ignores relative paths
    assert assets.cache_dir() == tmp_path / "home" / ".cache" / "pcnl-twin"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert assets.cache_dir() == tmp_path / "home" / ".cache" / "pcnl-twin"


def test_the_test_session_caches_in_a_temporary_folder():
    cache = assets.cache_dir()
    assert "PCNL_CACHE_DIR" in os.environ
    assert not cache.is_relative_to(Path.home() / ".cache") and not cache.is_relative_to(REPO)


def test_the_default_field_is_cached_in_the_user_cache(monkeypatch, tmp_path, default_scene):
    from haptics.defaults import default_field

    monkeypatch.setenv("PCNL_CACHE_DIR", str(tmp_path))
    baked = default_field(default_scene, target="stone_lower", grid_spacing_m=4e-3)
    assert baked.cache_path is not None and baked.cache_path.parent == tmp_path / "fields"


def test_the_shipped_files_are_found_through_the_assets_package():
    assert assets.path("scene.toml").is_file()
    assert assets.path("meca500", "meca500.urdf").is_file()
    assert sorted(p.name for p in assets.path("demos").glob("*.csv")) == [
        "stone_lower.csv",
        "stone_middle.csv",
        "stone_upper.csv",
    ]


def _run(args, **kw) -> subprocess.CompletedProcess:
    done = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=600, **kw)
    assert done.returncode == 0, (
        f"{' '.join(map(str, args))} failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    )
    return done


@pytest.mark.wheel
def test_the_installed_wheel_rehearses_from_any_folder_with_its_own_assets(tmp_path):
    source = tmp_path / "source"
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(*SOURCE_COPY_IGNORED))
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            source,
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            tmp_path / "dist",
        ],
        cwd=source,
    )
    (wheel,) = (tmp_path / "dist").glob("pcnl_twin-*.whl")
    shipped = set(zipfile.ZipFile(wheel).namelist())
    asset_files = {p.relative_to(source / "assets").as_posix() for p in (source / "assets").rglob("*") if p.is_file()}
    missing = {f for f in asset_files - ASSET_GENERATORS if f"assets/{f}" not in shipped}
    assert not missing, f"assets missing from the wheel (add them to [tool.setuptools.package-data]): {sorted(missing)}"
    c_kernel_built_here = any((REPO / "ik").glob("_ckernel*.so"))
    if c_kernel_built_here:  # a C compiler works on this machine: the wheel must carry both extensions too
        assert any(n.startswith("ik/_ckernel") and n.endswith(".so") for n in shipped), sorted(shipped)
        assert any(n.startswith("drivers/meca500/_sendguard") and n.endswith(".so") for n in shipped), sorted(shipped)
    shutil.rmtree(source)  # nothing can be read from the copy any more

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv])
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", wheel])
    site_packages = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]).stdout.strip())
    # the dependencies come from the project venv; its .pth files (the editable install's finder) are not run
    dependency_dirs = sorted({sysconfig.get_path("purelib"), sysconfig.get_path("platlib")})
    (site_packages / "project_dependencies.pth").write_text("".join(d + "\n" for d in dependency_dirs))
    (site_packages / "open_log.pth").write_text(OPEN_LOG_PTH)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    installed = json.loads(_run([python, "-c", WHERE_FROM], cwd=elsewhere, env=env).stdout)
    for module_file in installed["modules"]:
        assert Path(module_file).is_relative_to(site_packages), f"{module_file} is not from the fresh venv"
    assert Path(installed["assets"]) == site_packages / "assets"
    assert Path(installed["scene"]) == site_packages / "assets" / "scene.toml"
    if c_kernel_built_here:
        assert installed["ckernel"] is not None and Path(installed["ckernel"]).is_relative_to(site_packages)

    open_log = tmp_path / "opened.txt"
    done = _run(
        [venv / "bin" / "pcnl-twin", "rehearse", "--stone", "stone_lower", "--mode", "none"],
        cwd=elsewhere,
        env={**env, "PCNL_TEST_OPEN_LOG": str(open_log)},
    )
    assert "wrote out/rehearsal/summary.json" in done.stdout
    assert (elsewhere / "out" / "rehearsal" / "summary.json").is_file()
    opened = {
        Path(os.path.abspath(os.path.join(elsewhere, p))) for p in open_log.read_text(encoding="utf-8").splitlines()
    }
    assert site_packages / "assets" / "scene.toml" in opened
    assert site_packages / "assets" / "meca500" / "meca500.urdf" in opened
    from_repo = sorted(str(p) for p in opened if p.is_relative_to(REPO) and not p.is_relative_to(REPO / ".venv"))
    assert not from_repo, f"the installed command read files of the source tree: {from_repo[:10]}"
