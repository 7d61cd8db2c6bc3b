"""The CSV text kernel (harness/coupling/kernels/csvtext.c): every float64 written exactly as
Python's repr, byte for byte; the rows of a results CSV exactly as the pure-Python csv_text;
never a byte past the buffer; and the Python fallback when the kernel cannot be loaded."""
from __future__ import annotations

import ctypes
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from harness.coupling.kernels import csvtext
from harness.coupling.kernels import gen_csvtext_tables as gen
from harness.coupling.kernels.build import KernelError, build
from harness.output import results
from harness.system.layout import COLUMNS


def python_lines(a: np.ndarray) -> str:
    return "\n".join(map(repr, a.ravel().tolist())) + "\n" if a.size else ""


def assert_same_as_repr(values) -> None:
    """The kernel's text of every value (one per row) equals repr's, byte for byte."""
    a = np.ascontiguousarray(values, dtype=np.float64).ravel()
    got, want = csvtext.rows_text(a.reshape(-1, 1)), python_lines(a)
    if got != want:
        g, w = got.split("\n"), want.split("\n")
        bad = [(a[i].view(np.uint64), g[i], w[i]) for i in range(min(len(g), len(w))) if g[i] != w[i]]
        pytest.fail(f"{len(bad)} of {a.size} values differ from repr, e.g. (bits, C, repr): {bad[:5]}")


def neighbours(a: np.ndarray, ulps: int = 2) -> np.ndarray:
    """a and the doubles up to `ulps` steps above and below each of its values."""
    out, up, down = [a], a.copy(), a.copy()
    for _ in range(ulps):
        up, down = np.nextafter(up, np.inf), np.nextafter(down, -np.inf)
        out += [up, down]
    return np.concatenate(out)


SPECIAL = [0.0, -0.0, 1.0, -1.0, 100.0, 0.1, 0.2, 0.3, 0.1 + 0.2, 1 / 3, 2 / 3, 1e-05, 0.0001, 1e16, 1.5e16,
           1234567890123456.0, 12345678901234567.0, 5e-324, -5e-324, 1e-323, 2.225073858507201e-308,
           2.2250738585072014e-308, 1.7976931348623157e308, -1.7976931348623157e308, 9.999999999999999e-05,
           9999999999999998.0, 1e15, 1e17, 2.0 ** 53, 2.0 ** 53 + 2, 2.0 ** 63, 2.0 ** 64, 123.456, 1e22, 1e23,
           4.35, 0.5, 0.25, 0.125, 2.5, 1.5e-7, 1e100, 1e-100, 1e-7, 9.5367431640625e-07, 5e-310,
           float("inf"), float("-inf"), float("nan"), -float("nan")]


def test_special_values() -> None:
    assert [csvtext.repr_text(x) for x in SPECIAL] == [repr(x) for x in SPECIAL]
    assert_same_as_repr(SPECIAL)
    # the largest subnormal, the smallest normal and their neighbours; NaNs of any sign and payload
    tiny = np.array([2.0 ** -1022, 2.0 ** -1074 * (2 ** 52 - 1)])
    assert_same_as_repr(neighbours(tiny, 3))
    nans = np.array([0x7FF8000000000000, 0xFFF8000000000000, 0x7FF0000000000001, 0xFFFFFFFFFFFFFFFF,
                     0x7FF0000000000000, 0xFFF0000000000000], dtype=np.uint64).view(np.float64)
    assert csvtext.rows_text(nans.reshape(-1, 1)) == "nan\nnan\nnan\nnan\ninf\n-inf\n"


def test_powers_of_ten_two_and_their_neighbours() -> None:
    p10 = np.array([10.0 ** k for k in range(-30, 31)] + [float(f"1e{k}") for k in range(-323, 309)]
                   + [float(f"{d}e{k}") for d in (2, 5, 9.5, 9.999999999999999) for k in range(-320, 308)])
    p2 = np.ldexp(1.0, np.arange(-1074, 1024))   # a closer lower neighbour (except 2^-1074, 2^-1022)
    p2_odd = np.concatenate([p2[:-2] * 3, p2[:-3] * 5])   # (no overflow)
    values = neighbours(np.concatenate([p10, p2, p2_odd]), 3)
    assert_same_as_repr(np.concatenate([values, -values]))


def test_integers_and_the_positional_boundaries() -> None:
    ints = [np.arange(c - 2000, c + 2000, dtype=np.float64) for c in (1e15, 2.0 ** 53, 1e16, 1e17)]
    ints.append(np.arange(0, 5000, dtype=np.float64))
    edges = np.array([1e-4, 9.999999999999999e-05, 1e16, 9999999999999998.0, 1e-5, 1e15, 0.001])
    halves = np.arange(2.0 ** 50, 2.0 ** 50 + 200) + np.array([[0.0], [0.25], [0.5], [0.75]])
    assert_same_as_repr(np.concatenate(ints + [neighbours(edges, 50), halves.ravel()]))


def test_exact_decimals_and_ties() -> None:
    """Doubles read from short decimals (the digit removal reaches exact zeros) and doubles whose
    exact value is a short decimal (m * 2^e for small |e|: the exact ties of the last digit)."""
    rng = np.random.default_rng(7)
    digits = rng.integers(1, 10 ** 6, size=20000)
    exps = rng.integers(-320, 300, size=20000)
    decimals = np.array([float(f"{d}e{e}") for d, e in zip(digits.tolist(), exps.tolist())])
    m = rng.integers(2 ** 52, 2 ** 53, size=40000)
    e = rng.integers(-8, 30, size=40000)
    assert_same_as_repr(np.concatenate([decimals, np.ldexp(m.astype(np.float64), e)]))


def test_random_bit_patterns() -> None:
    """2 million doubles with uniformly random bits: every exponent, subnormals, both signs."""
    bits = np.random.default_rng(20240601).integers(0, 2 ** 64, size=2_000_000, dtype=np.uint64)
    assert_same_as_repr(bits.view(np.float64))


def test_typical_values() -> None:
    """Over a million values as a simulation writes them: uniform * 10^k, and smooth signals."""
    rng = np.random.default_rng(3)
    uniform = [rng.uniform(-1, 1, 32000) * 10.0 ** k for k in range(-12, 13)]
    t = np.cumsum(rng.uniform(1e-7, 1e-3, 20000))
    signals = [t, np.sin(t), 1e-3 * np.cos(3 * t), np.exp(-t), t * 1e-9, np.sqrt(t), 12.0 * np.tanh(t - 2),
               0.05 * np.sin(40 * t) ** 3, (t * 1e4).round() / 1e4, t.astype(np.float32).astype(np.float64)]
    assert_same_as_repr(np.concatenate(uniform + signals * 2 + [rng.normal(size=200000)]))


def simulation_rows(n: int, rng: np.random.Generator) -> np.ndarray:
    t = np.cumsum(rng.uniform(1e-6, 2e-3, n))
    cols = [t]
    for c in range(len(COLUMNS) - 1):
        cols.append((c + 1) * 0.3 * np.sin((c + 1) * t + c) * np.exp(-0.1 * t) + rng.normal(0, 1e-6, n))
    rows = np.stack(cols, axis=1)
    rows[0, 1:] = 0.0
    return rows


@pytest.mark.parametrize("shape", [(0, 16), (1, 1), (7, 3), (100, 16), (3, 0)])
def test_rows_structure(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    a = rng.normal(size=shape) * 10.0 ** rng.integers(-20, 20, size=shape)
    columns = tuple(f"c{i}" for i in range(shape[1]))
    want = results.csv_text_python(a, columns)
    assert want.split("\n", 1)[1] == csvtext.rows_text(a)
    assert results.csv_text(a, columns) == want
    # a non-contiguous view and ints go through the same conversion
    assert csvtext.rows_text(np.asfortranarray(a)) == csvtext.rows_text(a)
    assert csvtext.rows_text(np.arange(6).reshape(2, 3)) == "0.0,1.0,2.0\n3.0,4.0,5.0\n"


def call_csv_rows(a: np.ndarray, cap: int, guard: int = 64) -> tuple[int, bytes, bytes]:
    """csv_rows into a buffer of cap bytes followed by guard bytes 0xA5: (result, the cap bytes,
    the guard bytes after them)."""
    buf = (ctypes.c_char * (cap + guard)).from_buffer(bytearray(b"\xa5" * (cap + guard)))
    n = csvtext.library().csv_rows(a.ctypes.data, a.shape[0], a.shape[1], ctypes.addressof(buf), cap)
    raw = bytes(buf)
    return n, raw[:cap], raw[cap:]


def test_csv_rows_too_small_a_buffer() -> None:
    rng = np.random.default_rng(11)
    a = np.ascontiguousarray(rng.normal(size=(20, 5)) * 10.0 ** rng.integers(-310, 300, size=(20, 5)))
    a[0, :3] = [-1.2345678901234567e-308, np.nan, -np.inf]
    text = csvtext.rows_text(a).encode()
    n = len(text)
    n_ok, body, guard = call_csv_rows(a, n)
    assert n_ok == n and body == text and guard == b"\xa5" * 64
    for cap in sorted({0, 1, 2, 10, 24, 25, 26, n // 3, n // 2, n - 30, n - 25, n - 24, n - 2, n - 1}):
        r, body, guard = call_csv_rows(a, cap)
        assert r == -1, cap
        assert guard == b"\xa5" * 64, f"cap {cap}: a byte written past the buffer"
    assert csvtext.library().csv_rows(a.ctypes.data, 0, 5, None, 0) == 0
    assert csvtext.library().csv_rows(a.ctypes.data, -1, 5, None, 0) == -1


def test_csv_text_the_kernel_and_python_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    rows = simulation_rows(5000, np.random.default_rng(5))
    used = []
    real = csvtext.rows_text
    monkeypatch.setattr(csvtext, "rows_text", lambda a: (used.append(a.shape), real(a))[1])
    text = results.csv_text(rows)
    assert used == [rows.shape]   # the kernel wrote it, not the fallback
    assert text == results.csv_text_python(rows)
    assert text.startswith(",".join(COLUMNS) + "\n") and text.count("\n") == 5001
    with pytest.raises(ValueError):
        results.csv_text(rows[:, :3])


def test_csv_text_falls_back_to_python(monkeypatch: pytest.MonkeyPatch) -> None:
    rows = simulation_rows(300, np.random.default_rng(6))
    calls = []

    def broken(path: Path | None = None):
        calls.append(path)
        raise KernelError("the csvtext kernel cannot be built (test)")

    monkeypatch.setattr(csvtext, "library", broken)
    assert results.csv_text(rows) == results.csv_text_python(rows)
    assert calls, "csv_text did not try the kernel"


def test_a_library_that_does_not_load_is_a_kernel_error(tmp_path: Path) -> None:
    bad = tmp_path / "libcsvtext.so"
    bad.write_bytes(b"not an ELF file")   # newer than the sources: not rebuilt, and refused by dlopen
    with pytest.raises(KernelError):
        csvtext.library(bad)


def test_threads() -> None:
    """The kernel keeps no state: threads writing different arrays at once get their own text."""
    rng = np.random.default_rng(9)
    arrays = [simulation_rows(3000, rng) for _ in range(4)]
    want = [csvtext.rows_text(a) for a in arrays]
    got: list[str | None] = [None] * 4

    def work(i: int) -> None:
        for _ in range(3):
            got[i] = csvtext.rows_text(arrays[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert got == want


def test_builds_with_the_strict_flags(tmp_path: Path) -> None:
    """csvtext.c compiles with build.py's flags (-Wall -Wextra -Werror) and the library works."""
    lib = csvtext.library(build("csvtext", tmp_path / "libcsvtext.so"))
    buf = ctypes.create_string_buffer(32)
    n = lib.repr_double(-1.5e-7, buf)
    assert buf.raw[:n] == b"-1.5e-07"


def test_tables_header_is_current() -> None:
    """csvtext_tables.h is what gen_csvtext_tables.py writes (regenerate it after a change)."""
    assert gen.HEADER.read_text() == gen.header_text()
    assert gen.main(["--check"]) == 0


def test_the_tables_multiplications_are_exact() -> None:
    """For every exponent and every multiplicand 1 <= m <= 2^55 the kernel's 64x128-bit
    multiply-and-shift is the exact floor (Ryu's requirement), proved by gen.verify()."""
    gen.verify()


def test_the_verifier_search_is_right() -> None:
    """first_in_range / first_with_residue (the search verify() relies on) against brute force."""
    rng = np.random.default_rng(13)
    for _ in range(3000):
        m = int(rng.integers(1, 400))
        a, c = int(rng.integers(0, m)), int(rng.integers(0, m))
        lo = int(rng.integers(0, m))
        hi = int(rng.integers(lo, m))
        brute = next((x for x in range(2 * m + 1) if lo <= (a * x) % m <= hi), None)
        assert gen.first_in_range(a, m, lo, hi) == brute
        brute = next((x for x in range(2 * m + 1) if lo <= (c + a * x) % m <= hi), None)
        assert gen.first_with_residue(a, m, c, lo, hi) == brute


if __name__ == "__main__":   # PYTHONPATH=. python tests/test_csv_text.py N [SEED]: N million random bit patterns
    n = int(float(sys.argv[1]) * 1e6) if len(sys.argv) > 1 else 20_000_000
    rng = np.random.default_rng(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
    for start in range(0, n, 2_000_000):
        assert_same_as_repr(rng.integers(0, 2 ** 64, size=min(2_000_000, n - start), dtype=np.uint64).view(np.float64))
    print(f"{n} random bit patterns: the same text as repr")
