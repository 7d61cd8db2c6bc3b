"""``python -m harness``: see harness/cli.py or ``python -m harness --help``."""
import os
import sys

# numpy's OpenBLAS keeps a thread per core that spins between calls: the harness's linear algebra
# is on 2x2 to 10x10 matrices, and its worker processes already use every core (a user's setting
# wins)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

try:
    from harness.cli import main  # noqa: E402 (after the environment it reads at import)
except ModuleNotFoundError as exc:  # a Python without the pinned requirements (not the .venv)
    sys.exit(f"harness: {exc} in {sys.executable}: run it with the environment ./build.sh sets up, "
             f".venv/bin/python -m harness ...")


def console_main() -> int:
    """The console script ``rled-harness`` (pyproject.toml): the same as ``python -m harness``."""
    return main()


if __name__ == "__main__":
    sys.exit(main())
