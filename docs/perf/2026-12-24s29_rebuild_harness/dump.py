"""Dump one member's state after 1500 steps of the fit's flow (its position, disks, table, bonds) for harness.cc."""
import json
import sys

import numpy as np

from snowjax.cli import fit_settings
from snowjax.engine import BatchEngine
from snowjax.io import read_result, warm_start_from_dataset
from snowjax.setup import build_column
warm = sys.argv[1]; ea, ef, mg = map(float, sys.argv[2:5]); out = sys.argv[5]
base, spec = fit_settings(False)
ws = warm_start_from_dataset(read_result(warm, attrs=()), warm)
column = build_column(base.config, base.seed)
eng = BatchEngine(column, base)
s = eng.adopt([eng.warm_state(ws)])
p = eng.params(np.array([ea]), np.array([ef]), np.array([mg]))
s, _ = eng.run_chunk(s, p, 1500)
b = eng.sim.builder
t = s.neighbors
np.asarray(s.position[0], np.float32).tofile(out + "_pos.bin")
np.asarray(b.radius, np.float32).tofile(out + "_rad.bin")
np.asarray(b.mass, np.float32).tofile(out + "_mass.bin")
np.asarray(b.mobile, np.int32).tofile(out + "_mob.bin")
np.asarray(t.nbr[0], np.int32).tofile(out + "_nbr.bin")
np.asarray(s.history.bond[0], np.float32).tofile(out + "_bond.bin")
meta = dict(n=int(b.n_total), K=int(t.nbr.shape[-2]), Kr=int(t.rev_row.shape[-2]), R=int(t.nbr.shape[-1]),
            n_cx=b.n_cx, n_cy=b.n_cy, cap=int(t.cell_capacity), cell_x=b.cell_x, cell_y=b.cell_y,
            y_offset=b.y_offset, length=b.config.length, skin=b.config.skin)
print(meta)
json.dump(meta, open(out + "_meta.json", "w"))
