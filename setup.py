"""Everything is in pyproject.toml but one file: lqrl-gymnasium.pth, which setuptools cannot
place in site-packages by configuration. It registers `lqrl/ACC-v0` as soon as gymnasium is
imported (`lqrl.registration`), since Gymnasium 1.x no longer loads plugin entry points."""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

PTH = "lqrl-gymnasium.pth"


class BuildWithPth(build_py):
    def _target(self) -> Path:
        # An editable install's wheel is assembled in install_lib, not build_lib.
        if getattr(self, "editable_mode", False):
            return Path(self.get_finalized_command("install").install_lib) / PTH
        return Path(self.build_lib) / PTH

    def run(self) -> None:
        super().run()
        self.copy_file(str(Path(__file__).parent / PTH), str(self._target()))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), str(self._target())]


setup(cmdclass={"build_py": BuildWithPth})
