"""The row layouts shared by the schemes, the observers, the results folder and the C kernels,
written once.

Two layouts:

- ``COLUMNS``: a recorded row, the CSV columns of a results folder (results.py) and the rows the
  Newton kernel writes: t, the reference, the plant's outputs, the controller's outputs and
  ||q_tilde||.
- ``BUF_COLS``: one row of the explicit schemes' block buffer, in the order the FMI calls read
  and write it (plant outputs | reference | controller outputs), so that each fmi2GetReal /
  fmi2SetReal reads or writes one contiguous slice of a row: ``OFF_PLANT_OUT``, ``OFF_CTRL_IN``
  (the controller's inputs q, I_P, q_d, q_d_dot are PLANT_OUT[2:6] followed by the reference),
  ``OFF_CTRL_OUT``.

The C kernels get the CSV layout from ``c_header()`` (written next to the built library as
layout.h) and the buffer's offsets and width from their caller.
"""
from __future__ import annotations

from dataclasses import dataclass

PLANT_OUT = ("q_dot[1]", "q_dot[2]", "q[1]", "q[2]", "I_P[1]", "I_P[2]")
PLANT_IN = ("u_P[1]", "u_P[2]")
REFERENCE = ("q_d[1]", "q_d[2]", "q_d_dot[1]", "q_d_dot[2]")
CTRL_IN = PLANT_OUT[2:6] + REFERENCE
CTRL_OUT = ("u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]")

COLUMNS: tuple[str, ...] = (
    ("t",) + REFERENCE + ("q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]") + CTRL_OUT
    + ("q_tilde_norm",))
N_COLUMNS = len(COLUMNS)
COL = {n: i for i, n in enumerate(COLUMNS)}

BUF_COLS = PLANT_OUT + REFERENCE + CTRL_OUT
W = len(BUF_COLS)
BUF = {n: i for i, n in enumerate(BUF_COLS)}
OFF_PLANT_OUT, OFF_CTRL_IN, OFF_CTRL_OUT = BUF["q_dot[1]"], BUF["q[1]"], BUF["u_P[1]"]
OFF_REFERENCE = BUF["q_d[1]"]
# the buffer columns of COLUMNS[1:-1] (t and ||q_tilde|| are not in the buffer)
CSV_FROM_BUF = tuple(BUF[n] for n in COLUMNS[1:-1])

# On a drive (a scenario's "drive" table) the controller reads what the sensors measure, the
# plant's q_m and I_m, not its true q and I_P: the buffer row then has them after the plant's
# outputs, so that the controller's inputs (q_m, I_m, the reference) are again one slice. The
# recorded row (COLUMNS) is the same: the true q and I_P, the commanded u_P.
SENSED = ("q_m[1]", "q_m[2]", "I_m[1]", "I_m[2]")


@dataclass(frozen=True)
class BufferLayout:
    """One row of the explicit schemes' block buffer: the plant's outputs read every step (in
    that order), the reference, the controller's outputs; the offsets of the FMI calls' slices."""

    plant_out: tuple[str, ...]
    cols: tuple[str, ...]

    @property
    def index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.cols)}

    @property
    def width(self) -> int:
        return len(self.cols)

    @property
    def off_pout(self) -> int:
        return self.cols.index(self.plant_out[0])

    @property
    def off_cin(self) -> int:
        """the controller's inputs: the last four plant outputs read, then the reference"""
        return self.cols.index(self.plant_out[-4])

    @property
    def off_cout(self) -> int:
        return self.cols.index(CTRL_OUT[0])

    @property
    def off_ref(self) -> int:
        return self.cols.index(REFERENCE[0])

    @property
    def csv_from_buf(self) -> tuple[int, ...]:
        return tuple(self.cols.index(n) for n in COLUMNS[1:-1])


IDEAL_LAYOUT = BufferLayout(PLANT_OUT, BUF_COLS)
DRIVE_LAYOUT = BufferLayout(PLANT_OUT + SENSED, PLANT_OUT + SENSED + REFERENCE + CTRL_OUT)

# what the divergence guard checks: the FMUs' outputs, each group with its runaway limit
CHECKED = PLANT_OUT + CTRL_OUT
LIMITS = (("I_P", "max_abs_I_P"), ("u_P", "max_abs_u_P"), ("q", "max_abs_q"))

UNITS = {"t": "s", "q": "rad", "q_dot": "rad/s", "I_P": "A", "u_P": "V", "s_hat": "rad", "q_d": "rad",
         "q_d_dot": "rad/s", "q_tilde_norm": "rad"}


def base_name(col: str) -> str:
    return col.split("[")[0]


def unit(col: str) -> str:
    return UNITS.get(base_name(col), "")


def c_name(col: str) -> str:
    """COL_Q_D_1 for q_d[1]."""
    return "COL_" + col.replace("[", "_").replace("]", "").upper()


def c_header() -> str:
    """layout.h for the C kernels: the index of every column of a recorded row."""
    lines = ["/* Generated from harness/system/layout.py -- do not edit. The columns of a recorded row. */",
             "#ifndef HARNESS_LAYOUT_H", "#define HARNESS_LAYOUT_H",
             f"#define LAYOUT_COLS {N_COLUMNS}"]
    lines += [f"#define {c_name(n)} {i}" for i, n in enumerate(COLUMNS)]
    lines += ["#endif", ""]
    return "\n".join(lines)
