"""Run a small sweep and save its per-sample numbers: `python sweep_worker.py OUT [PID NPROC PORT]`.

With PID/NPROC/PORT it first joins a `jax.distributed` cluster on 127.0.0.1 (CPU, gloo).
"""

import sys

import jax

if len(sys.argv) > 2:
    pid, nproc, port = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # a cached CPU-collectives program aborted in the all-gather: no persistent cache here
    jax.config.update("jax_enable_compilation_cache", False)
    jax.distributed.initialize(
        coordinator_address=f"127.0.0.1:{port}", num_processes=nproc, process_id=pid
    )
else:
    pid = 0

import numpy as np  # noqa: E402

import pendax as px  # noqa: E402

case = px.paper_case("i", n=3)
res = px.sweep(case.p, case.controller, case.smc, case.theta0, px.paper_uncertainty(3), 10, seed=7,
               t1=0.5, chunk_size=4)  # fmt: skip
if pid == 0:
    np.savez(sys.argv[1], devices=res.devices, processes=res.processes,
             **{k: v for k, v in res.stats.items()}, **{f"p_{k}": v for k, v in res.params.items()})  # fmt: skip
