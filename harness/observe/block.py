"""Block: consecutive rows of a run, as a scheme hands them to the observers."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.system.layout import COL, CSV_FROM_BUF, N_COLUMNS


@dataclass
class Block:
    """Rows k[0] .. k[-1] of a run (row k: the values at time t[k]).

    rows: in the layout ``index`` (layout.BUF for the explicit schemes' buffer, layout.COL for
    recorded rows); amax: each column's max |value| over the valid rows (NaN where one is NaN);
    q_tilde_norm, j_max: ||q_tilde|| of each row and its first argmax; valid: the complete rows
    (fewer than len(rows) when an FMU call failed in row ``valid``, whose columns ``partial``
    were already set); final: the block ends the run; steps: the steps it took; t_done: the
    time reached."""

    t: np.ndarray
    k: np.ndarray
    rows: np.ndarray
    index: dict[str, int]
    amax: np.ndarray
    q_tilde_norm: np.ndarray
    j_max: int
    valid: int
    final: bool
    steps: int
    t_done: float
    partial: tuple[str, ...] = ()
    csv_cols: tuple[int, ...] = CSV_FROM_BUF   # the buffer columns of COLUMNS[1:-1] (layout.BufferLayout)

    def recorded(self, sel: np.ndarray) -> np.ndarray:
        """The selected rows in the layout of a recorded row (layout.COLUMNS)."""
        if self.index is COL:
            return self.rows[sel]
        rec = np.empty((sel.size, N_COLUMNS))
        rec[:, 0] = self.t[sel]
        rec[:, 1:-1] = self.rows[sel[:, None], np.array(self.csv_cols, dtype=np.intp)]
        rec[:, -1] = self.q_tilde_norm[sel]
        return rec


def recorded_rows_block(rows: np.ndarray, k0: int, final: bool, steps: int) -> Block:
    """A Block of rows already in the recorded layout (the variable-step schemes' rows)."""
    nrm = rows[:, COL["q_tilde_norm"]]
    m = rows.shape[0]
    amax = np.abs(rows).max(axis=0) if m else np.zeros(rows.shape[1])
    return Block(t=rows[:, 0], k=np.arange(k0, k0 + m, dtype=np.int64), rows=rows, index=COL, amax=amax,
                 q_tilde_norm=nrm, j_max=int(np.argmax(nrm)) if m else 0, valid=m, final=final, steps=steps,
                 t_done=float(rows[-1, 0]) if m else 0.0)



