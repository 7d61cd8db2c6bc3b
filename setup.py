"""The wheel's build step beside pyproject.toml: it copies the FMUs of dist/ (./build.sh makes
them) into the package as harness/fmus/, where an installed harness finds them
(harness/system/paths.py). An editable install uses the clone's dist/ directly."""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPy(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        dist = Path(__file__).resolve().parent / "dist"
        fmus = sorted(dist.glob("*.fmu"))
        if not fmus:
            self.warn("dist/ has no FMUs (run ./build.sh first): the installed harness will ask for "
                      "--plant and --controller")
            return
        target = Path(self.build_lib) / "harness" / "fmus"
        shutil.rmtree(target, ignore_errors=True)  # no FMU of an earlier build
        target.mkdir(parents=True)
        for f in fmus:
            shutil.copy2(f, target / f.name)


setup(cmdclass={"build_py": BuildPy})
