"""The state layout is written in one place: ``src/strapnav/ekf/state.py``.

An AST scan of the sources flags any literal number (or literal slice) used to index a
state, covariance, Jacobian or aux array anywhere else, e.g. ``x[:, 6:9]`` or
``P[8, 8]``; such code must use the named indices and slices of ``ekf/state.py``
(``ATT``, ``E_YAW`` ...) or the named accessors of ``Solution``/``OutputRow``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from conftest import ROOT

#: array names that hold states, covariances, error-state Jacobians or aux memory
STATE_ARRAYS = {
    "x", "x0", "x1", "x_eval", "x_before", "xj", "xs", "xpost", "xprior", "x_out", "x_nom",
    "rec_xprior", "rec_xpost", "dx", "sd", "sd_out", "sds", "P", "P0", "Ps", "Pprior", "Ppost",
    "rec_Pprior", "rec_Ppost", "H", "Hm", "phi", "phi_acc", "hist_x", "aux", "aux0", "F", "Q", "K",
}
#: attributes that hold them (``sol.x``, ``row.sd``, ``ekf.P``, ``init.aux0`` ...)
STATE_ATTRS = {"x", "x0", "sd", "P", "P0", "aux", "aux0", "hist_x", "x_prior", "x_post", "P_prior", "P_post"}
#: (m, N_ERROR) arrays: a lone index selects measurement rows, not states
MEASUREMENT_ROWS_FIRST = {"H", "Hm"}
ALLOWED = {Path("src/strapnav/ekf/state.py")}


def _literal(node: ast.AST) -> bool:
    if isinstance(node, ast.Constant) and isinstance(node.value, int) and not isinstance(node.value, bool):
        return True
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return _literal(node.operand)
    if isinstance(node, ast.Slice):
        return any(b is not None and _literal(b) for b in (node.lower, node.upper))
    return False


def literal_state_indices(source: str) -> list[tuple[int, str]]:
    """(line, text) of every subscript of a state-like array whose last index is a
    literal number or a slice with a literal bound. A line may opt out with the comment
    ``# not-state: Score columns`` (arrays of :class:`strapnav.sim.evaluate.Score`, whose
    columns are its own)."""
    out = []
    skip = {i + 1 for i, ln in enumerate(source.splitlines()) if ln.rstrip().endswith("# not-state: Score columns")}
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Subscript):
            continue
        base = node.value
        name = base.id if isinstance(base, ast.Name) else None
        attr = base.attr if isinstance(base, ast.Attribute) else None
        if name not in STATE_ARRAYS and attr not in STATE_ATTRS:
            continue
        idx = node.slice
        if name in MEASUREMENT_ROWS_FIRST and not isinstance(idx, ast.Tuple):
            continue  # H[:m]: measurement rows
        last = idx.elts[-1] if isinstance(idx, ast.Tuple) and idx.elts else idx
        if _literal(last) and node.lineno not in skip:
            out.append((node.lineno, ast.unparse(node)))
    return out


def _sources() -> list[Path]:
    files = sorted((ROOT / "src" / "strapnav").rglob("*.py")) + sorted((ROOT / "scripts").glob("*.py"))
    files += sorted((ROOT / "tests").glob("*.py"))
    return [f for f in files if f.relative_to(ROOT) not in ALLOWED]


def test_the_scan_catches_literal_indices() -> None:
    bad = "a = sol.x[:, 6:9]\nb = P[8, 8]\nc = x[0]\nd = row.sd[-1]\ne = aux[3]\nf = H[0, 8]\n"
    good = "a = sol.x[:, ATT]\nb = P[E_YAW, E_YAW]\nc = x[I_LAT]\nd = sol.x[-1, :]\ne = out[:, 3]\nf = H[:3]\n"
    assert [ln for ln, _ in literal_state_indices(bad)] == [1, 2, 3, 4, 5, 6]
    assert literal_state_indices(good) == []


def test_no_literal_state_index_outside_state_py() -> None:
    found = []
    for f in _sources():
        for line, text in literal_state_indices(f.read_text()):
            found.append(f"{f.relative_to(ROOT)}:{line}: {text}")
    assert not found, "literal state indices (use strapnav.ekf.state names):\n" + "\n".join(found)


def test_layout_is_consistent() -> None:
    """Names, slices and scalar indices of state.py agree with each other."""
    from strapnav.ekf import state as st

    assert len(st.STATE_NAMES) == st.N_NOMINAL and len(st.ERROR_NAMES) == st.N_ERROR
    covered = np.zeros(st.N_NOMINAL, dtype=int)
    for sl in st.BLOCKS.values():
        covered[sl] += 1
    assert (covered == 1).all()  # the blocks tile the nominal state exactly once
    assert st.STATE_NAMES[st.I_YAW] == "yaw" and st.ERROR_NAMES[st.E_YAW] == "dyaw"
    assert st.STATE_NAMES[st.I_BB] == "barob" and st.ERROR_NAMES[st.E_D] == "dD"
    assert len({st.W_COV_ACC, st.W_DT_IMU, st.W_HIST_I, st.W_HIST_N, st.W_FLAGS}) == 5
    assert st.W_GYRO + 3 == st.W_ACCEL
    scalars = [st.W_VEL_NIS, st.W_VEL_T, st.W_VEL_BAD_SINCE, st.W_YAW_RESETS, st.W_LAST_YAW_RESET,
               st.W_MAG_OFF, st.W_YAW_DIS_SINCE, st.W_GSF_YAW_T, st.W_MAG_NIS, st.W_MAG_T, st.W_MAG_DIS_SINCE,
               st.W_MAG_NIS_BASE, st.W_MAG_BACK_NIS, st.W_MAG_BACK_T, st.W_MAG_BACK_SINCE, st.W_MAG_BACK_TURN,
               st.W_MAG_BACK_YAW, st.W_MAG_RELEASE_T, st.W_COV_BIN, st.W_COV_EPOCH]
    assert sorted(scalars) == list(range(st.W_ACCEL + 3, st.W_GSF))  # no gaps, no overlaps
    from strapnav.ekf import gsf

    assert st.GSF_SIZE == gsf.gsf_new(st.GSF_MODELS).size and st.W_GSF + st.GSF_SIZE == st.N_WORK
    assert sorted(st.FLAG_NAMES) == [1, 2, 4, 8, 16, 32, 64, 128]


def test_readers_and_links_do_not_import_the_filter() -> None:
    """io/ maps formats and transports onto the sensor containers; the filter and the
    pipeline sit above it (log or link -> samples -> pipeline -> solution)."""
    bad = []
    for f in sorted((ROOT / "src" / "strapnav" / "io").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                mod = ("." * node.level) + (node.module or "")
                if any(part in mod.split(".") for part in ("ekf", "pipeline", "output", "compare")):
                    bad.append(f"{f.name}:{node.lineno}: from {mod} import ...")
            elif isinstance(node, ast.Import):
                bad += [f"{f.name}:{node.lineno}: import {a.name}" for a in node.names
                        if a.name.startswith(("strapnav.ekf", "strapnav.pipeline"))]
    assert not bad, "\n".join(bad)
