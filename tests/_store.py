"""Reading a sweep's store back in the tests (tests/test_sweep_store.py, test_wiring.py,
test_dask_executor.py, test_dask_sweep.py)."""

import sqlite3

from hvs_jax import sweep


def stored_in(out):
    """(the ids of the stored chunks, every stored row's (experiment, setting, mode, seed, case))."""
    with sqlite3.connect(out / sweep.STORE) as con:
        chunks = [r[0] for r in con.execute("SELECT id FROM chunks")]
        rows = con.execute('SELECT experiment, setting, mode, seed, "case" FROM rows').fetchall()
    return chunks, rows
