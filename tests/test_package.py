"""Installable as a package: the wheel and the sdist build from the checkout, the wheel holds
every module and installs into a fresh environment whose `dcjax` runs, and the sdist carries
the configs, sweeps, test data with their licences, and docs."""

import os
import site
import subprocess
import sys
import tarfile
import zipfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_wheel_installs_and_runs_and_the_sdist_holds_the_walkthrough(tmp_path):
    built = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir",
                            str(tmp_path / "dist"), REPO], capture_output=True, text=True,
                           timeout=300)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    (sdist,) = (tmp_path / "dist").glob("*.tar.gz")
    modules = {os.path.relpath(os.path.join(d, f), REPO) for d, _, fs in
               os.walk(os.path.join(REPO, "dcjax")) for f in fs if f.endswith(".py")}
    assert modules <= set(zipfile.ZipFile(wheel).namelist())
    top = sdist.name[:-len(".tar.gz")]
    held = set(tarfile.open(sdist).getnames())
    for path in ("configs/cf21_nanobench_plant.toml", "sweeps/monte_carlo.toml", "LICENSE",
                 "tests/data/NANOBENCH_LICENSE", "tests/data/px4_sample_log_small.ulg",
                 "docs/index.md", "docs/js/mermaid/LICENSE", "CHANGELOG.md"):
        assert f"{top}/{path}" in held, path
    # a fresh environment that sees this one's dependencies (its site folders as plain path
    # entries, so this checkout's own editable install is not among them)
    env_dir = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True,
                   timeout=120)
    python = env_dir / "bin" / "python"
    own_site = subprocess.run([python, "-c", "import site; print(site.getsitepackages()[0])"],
                              capture_output=True, text=True, check=True).stdout.strip()
    with open(os.path.join(own_site, "dependencies.pth"), "w") as f:
        f.write("\n".join(site.getsitepackages()) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q",
                    "--no-deps", "--no-compile", str(wheel)], check=True, capture_output=True,
                   timeout=300)
    where = subprocess.run([python, "-c", "import dcjax; print(dcjax.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path, check=True)
    assert str(env_dir) in where.stdout, where.stdout
    version = subprocess.run([env_dir / "bin" / "dcjax", "--version"], capture_output=True,
                             text=True, cwd=tmp_path, check=True)
    import dcjax

    assert version.stdout.strip() == f"dcjax {dcjax.__version__}"
    check = subprocess.run([env_dir / "bin" / "dcjax", "vehicle", "check",
                            os.path.join(REPO, "configs", "cf21_nanobench_plant.toml")],
                           capture_output=True, text=True, cwd=tmp_path)
    assert check.returncode == 0 and ": ok (cf21_nanobench" in check.stdout, check.stderr
