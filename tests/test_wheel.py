"""The package as a new user gets it: a wheel built from the source, installed into a fresh venv
outside the checkout, runs `vslam --version` and `vslam demo` (which renders its sample on first
use: the wheel ships no images and nothing reads the checkout's folders).

No network: the wheel is built without build isolation (setuptools comes from the test's own
environment, `pip install -c constraints.txt -e '.[dev]'`), and the venv sees this
environment's site-packages for the dependencies through a `.pth` line, so only vslam itself
is installed, from the wheel, with `--no-deps --no-index`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from conftest import REPO_ROOT

#: What a source distribution holds of the checkout (the rest is tests, benchmarks, data).
SOURCES = ("pyproject.toml", "README.md", "vslam", "server")


def _run(cmd: list[str | Path], **kwargs: object) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        [str(c) for c in cmd], capture_output=True, text=True, timeout=300, **kwargs
    )
    assert result.returncode == 0, f"{cmd}\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """vslam's wheel, built from a copy of the sources (the build writes nothing into the
    checkout)."""
    from importlib.metadata import version

    setuptools_major = int(version("setuptools").split(".")[0])
    if setuptools_major < 77:
        pytest.fail(
            f"setuptools {version('setuptools')} cannot build vslam (needs >= 77, for the "
            "license field): pip install -c constraints.txt -e '.[dev]'"
        )
    root = tmp_path_factory.mktemp("wheel")
    src, dist = root / "src", root / "dist"
    src.mkdir()
    for name in SOURCES:
        if (REPO_ROOT / name).is_dir():
            shutil.copytree(
                REPO_ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__")
            )
        else:
            shutil.copy(REPO_ROOT / name, src / name)
    _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
        + ["--no-index", "-w", dist, src]
    )
    (built,) = dist.glob("vslam-*.whl")
    return built


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel installed; its dependencies are this environment's."""
    env_dir = tmp_path_factory.mktemp("venv") / "env"
    _run([sys.executable, "-m", "venv", "--without-pip", env_dir])
    python = env_dir / "bin" / "python"
    purelib = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
    ours = sysconfig.get_paths()["purelib"]
    # a plain path line: this environment's packages, but not its editable vslam (.pth files
    # inside a path added this way are not run)
    Path(purelib.stdout.strip(), "dependencies.pth").write_text(ours + "\n")
    _run(
        [sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps"]
        + ["--no-index", "--disable-pip-version-check", wheel]
    )
    return env_dir


def _clean_env(tmp: Path) -> dict[str, str]:
    """The environment of a new user's shell: no PYTHONPATH, a cache of its own."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["VSLAM_CACHE_DIR"] = str(tmp / "cache")
    return env


def test_the_wheel_ships_code_and_no_sample(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    assert "vslam/cli.py" in names and "server/app.py" in names
    assert "server/static/index.html" in names  # the jobs page
    assert not [n for n in names if n.endswith(".png")], "the sample is rendered, not shipped"
    assert not [n for n in names if n.startswith(("tests/", "benchmarks/"))]


def test_installed_wheel_runs_the_demo(venv: Path, tmp_path: Path) -> None:
    env = _clean_env(tmp_path)
    bin_dir = venv / "bin"
    where = _run(
        [bin_dir / "python", "-c", "import vslam, server; print(vslam.__file__, server.__file__)"],
        cwd=tmp_path,
        env=env,
    ).stdout.split()
    assert all(Path(p).is_relative_to(venv) for p in where), where
    assert _run([bin_dir / "vslam", "--version"], cwd=tmp_path, env=env).stdout.startswith("vslam ")
    demo = _run([bin_dir / "vslam", "demo", "--out", "demo"], cwd=tmp_path, env=env)
    assert "ATE RMSE" in demo.stdout, demo.stdout
    assert (tmp_path / "demo" / "summary.json").is_file()
    assert any((tmp_path / "cache" / "samples").iterdir())
