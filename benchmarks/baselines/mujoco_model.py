"""The paper's 10-body L-pendulum as an MJCF model for the ``mujoco`` package.

Conventions.  The model lives in MuJoCo's x-y plane with gravity along −y
(``gravity="0 -9.81 0"``), so the paper's (X, Y) plane is MuJoCo's (x, y) and a
counter-clockwise rotation in the paper is a positive rotation about +z: every
hinge axis is ``0 0 1``.  Each body frame sits at its upper hinge; at zero
joint angle its hinge line hangs along −y.  The lower hinge (the next body's
frame) is at (0, −l), the CM at b·l·(sin ψ, −cos ψ) (ψ counter-clockwise from
the hinge line).  MuJoCo joint angles are relative to the parent, so
q_i = θ_i − θ_{i−1} and θ_i = q_1 + … + q_i (the same for rates and
accelerations).

Inertia: J about the CM along z; the in-plane entries are set to 0.6·J each
(any positive values with Ixx + Iyy ≥ Izz satisfy the triangle inequality; they
never enter planar motion).  No geoms, contacts off, no joint damping
(the cubic d̂ cannot be expressed in MJCF): compare with the NumPy model with
ĉ = d̂ = 0 and no control.

``forward_dynamics_batch(states)`` gives θ̈ for a batch of (θ, θ̇) states, via
``mj_forward`` in a loop (``method='forward'``) or via ``mujoco.rollout`` with one
explicit-Euler step of length 1 s, for which qvel⁺ − qvel = qacc exactly up to
round-off (``method='rollout'``, multithreaded).
"""

from __future__ import annotations

import time

import numpy as np

from . import numpy_model as nm


def mjcf(
    p: nm.Pendulum | None = None,
    in_plane_fraction: float = 0.6,
    timestep: float = 1.0,
    integrator: str = "Euler",
) -> str:
    p = nm.paper_pendulum() if p is None else p

    def r(x):  # full-precision float literal
        return repr(float(x))

    lines = [
        '<mujoco model="udwadia_koganti_pendulum">',
        f'  <option gravity="0 {r(-p.g)} 0" timestep="{r(timestep)}" integrator="{integrator}">',
        '    <flag contact="disable" constraint="disable" energy="enable"/>',
        "  </option>",
        "  <worldbody>",
    ]
    indent = "    "
    for i in range(p.n):
        pos = "0 0 0" if i == 0 else f"0 {r(-p.l[i - 1])} 0"
        cx = p.b[i] * p.l[i] * np.sin(p.psi[i])
        cy = -p.b[i] * p.l[i] * np.cos(p.psi[i])
        Jin = in_plane_fraction * p.J[i]
        lines += [
            f'{indent}<body name="body{i + 1}" pos="{pos}">',
            f'{indent}  <joint name="hinge{i + 1}" type="hinge" axis="0 0 1" pos="0 0 0" '
            'damping="0" armature="0" frictionloss="0"/>',
            f'{indent}  <inertial pos="{r(cx)} {r(cy)} 0" mass="{r(p.m[i])}" '
            f'diaginertia="{r(Jin)} {r(Jin)} {r(p.J[i])}"/>',
        ]
        indent += "  "
    for _ in range(p.n):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines += ["  </worldbody>", "</mujoco>"]
    return "\n".join(lines)


def spec(p: nm.Pendulum | None = None, in_plane_fraction: float = 0.6, timestep: float = 1.0):
    """The model of `mjcf` built through `mujoco.MjSpec` (same bodies, joints, inertials and
    options). MuJoCo's XML parser refuses element nesting deeper than ~1,000 levels, so a
    chain of 1,000 bodies has no MJCF; the compiled models are identical for the chains both
    can express (qacc equal bit for bit at n = 10, `main`)."""
    import mujoco

    p = nm.paper_pendulum() if p is None else p
    s = mujoco.MjSpec()
    s.modelname = "udwadia_koganti_pendulum"
    s.option.gravity = [0.0, -float(p.g), 0.0]
    s.option.timestep = timestep
    s.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    s.option.disableflags = int(
        mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    )
    s.option.enableflags = int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    parent = s.worldbody
    for i in range(p.n):
        pos = [0.0, 0.0 if i == 0 else -float(p.l[i - 1]), 0.0]
        body = parent.add_body(name=f"body{i + 1}", pos=pos)
        body.add_joint(name=f"hinge{i + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        body.explicitinertial = True
        body.mass = float(p.m[i])
        cm = p.b[i] * p.l[i]
        body.ipos = [float(cm * np.sin(p.psi[i])), float(-cm * np.cos(p.psi[i])), 0.0]
        j_in = in_plane_fraction * float(p.J[i])
        body.inertia = [j_in, j_in, float(p.J[i])]
        parent = body
    return s


def build(p: nm.Pendulum | None = None):
    """Compiled model and data: from the MJCF text, or through `spec` for chains too deep
    for MuJoCo's XML parser (more than `MJCF_MAX_BODIES` bodies)."""
    import mujoco

    p = nm.paper_pendulum() if p is None else p
    if p.n <= MJCF_MAX_BODIES:
        model = mujoco.MjModel.from_xml_string(mjcf(p))
    else:
        model = spec(p).compile()
    return model, mujoco.MjData(model)


MJCF_MAX_BODIES = 300  # measured: 1,000 nested bodies exceed the XML parser's depth limit


def to_joint(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(θ, θ̇) absolute → (q, q̇) relative."""
    n = states.shape[-1] // 2
    th, thd = states[..., :n], states[..., n:]
    q = np.diff(th, axis=-1, prepend=0.0)
    qd = np.diff(thd, axis=-1, prepend=0.0)
    return q, qd


class MujocoPendulum:
    def __init__(self, p: nm.Pendulum | None = None, nthread: int = 2):
        import mujoco

        self.mujoco = mujoco
        self.p = nm.paper_pendulum() if p is None else p
        self.model, self.data = build(self.p)
        self.n = self.model.nv
        self.nthread = nthread
        self._datas = [mujoco.MjData(self.model) for _ in range(nthread)]
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.spec = spec
        self.nstate = mujoco.mj_stateSize(self.model, spec)
        # locate qpos/qvel inside the state vector by probing
        d = mujoco.MjData(self.model)
        d.qpos[:] = 1000 + np.arange(self.n)
        d.qvel[:] = 2000 + np.arange(self.n)
        s = np.empty(self.nstate)
        mujoco.mj_getState(self.model, d, s, spec)
        self.iq = np.array([int(np.flatnonzero(s == 1000 + k)[0]) for k in range(self.n)])
        self.iv = np.array([int(np.flatnonzero(s == 2000 + k)[0]) for k in range(self.n)])
        self._rollout = None

    def forward_dynamics_batch(self, states: np.ndarray, method: str = "forward") -> np.ndarray:
        """θ̈ (absolute) for states of shape (B, 2n) = (θ, θ̇)."""
        states = np.atleast_2d(np.asarray(states, float))
        q, qd = to_joint(states)
        if method == "forward":
            m, d = self.model, self.data
            qacc = np.empty_like(q)
            fwd = self.mujoco.mj_forward
            for k in range(q.shape[0]):
                d.qpos[:] = q[k]
                d.qvel[:] = qd[k]
                fwd(m, d)
                qacc[k] = d.qacc
        elif method == "rollout":
            from mujoco import rollout

            init = np.zeros((q.shape[0], self.nstate))
            init[:, self.iq] = q
            init[:, self.iv] = qd
            if self._rollout is None:
                self._rollout = rollout.Rollout(nthread=self.nthread)
            st, _ = self._rollout.rollout(self.model, self._datas, init, nstep=1)
            qacc = (st[:, 0, self.iv] - qd) / self.model.opt.timestep
        else:
            raise ValueError(method)
        return np.cumsum(qacc, axis=-1)

    def close(self):
        if self._rollout is not None:
            self._rollout.close()
            self._rollout = None


def random_states(rng, B, n=10, spread=np.pi, rate=3.0):
    return np.concatenate(
        [rng.uniform(-spread, spread, (B, n)) * 2, rng.uniform(-rate, rate, (B, n))], -1
    )


def agreement(B=1000, seed=0, method="forward", mp: MujocoPendulum | None = None) -> dict:
    """max |θ̈_mujoco − θ̈_numpy| (undamped, uncontrolled) over random states."""
    mp = MujocoPendulum() if mp is None else mp
    p0 = mp.p.replace(c_hat=np.zeros(mp.n), d_hat=np.zeros(mp.n))
    X = random_states(np.random.default_rng(seed), B, mp.n)
    a_mj = mp.forward_dynamics_batch(X, method)
    a_np = nm.uncontrolled_accel(p0, X[:, : mp.n], X[:, mp.n :])
    err = np.abs(a_mj - a_np)
    return dict(
        method=method,
        B=B,
        max_abs=float(err.max()),
        max_rel=float((err / np.maximum(np.abs(a_np), 1.0)).max()),
        max_acc=float(np.abs(a_np).max()),
    )


def throughput(
    batches=(1, 64, 1024), method="forward", mp: MujocoPendulum | None = None, min_time=0.5
) -> dict:
    """states/s of forward_dynamics_batch for each batch size."""
    mp = MujocoPendulum() if mp is None else mp
    rng = np.random.default_rng(1)
    out = {}
    for B in batches:
        X = random_states(rng, B, mp.n)
        mp.forward_dynamics_batch(X, method)  # warm-up
        reps, t0 = 0, time.perf_counter()
        while True:
            mp.forward_dynamics_batch(X, method)
            reps += 1
            el = time.perf_counter() - t0
            if el > min_time:
                break
        out[B] = B * reps / el
    return out


def numpy_throughput(batches=(1, 64, 1024), min_time=0.5) -> dict:
    """The same for the batched NumPy model (undamped M⁻¹Q), for comparison."""
    p = nm.paper_pendulum()
    p0 = p.replace(c_hat=np.zeros(p.n), d_hat=np.zeros(p.n))
    rng = np.random.default_rng(1)
    out = {}
    for B in batches:
        X = random_states(rng, B, p.n)
        reps, t0 = 0, time.perf_counter()
        while True:
            nm.uncontrolled_accel(p0, X[:, : p.n], X[:, p.n :])
            reps += 1
            el = time.perf_counter() - t0
            if el > min_time:
                break
        out[B] = B * reps / el
    return out


def spec_agreement(n: int = 10, B: int = 100, seed: int = 0) -> float:
    """max |qacc_MJCF - qacc_MjSpec| over B random states of the undamped n-body chain."""
    import mujoco

    p = nm.paper_pendulum(n=n, c_hat=0.0, d_hat=0.0)
    models = (mujoco.MjModel.from_xml_string(mjcf(p)), spec(p).compile())
    datas = [mujoco.MjData(m) for m in models]
    q, qd = to_joint(random_states(np.random.default_rng(seed), B, n))
    err = 0.0
    for k in range(B):
        acc = []
        for m, d in zip(models, datas, strict=True):
            d.qpos[:], d.qvel[:] = q[k], qd[k]
            mujoco.mj_forward(m, d)
            acc.append(d.qacc.copy())
        err = max(err, float(np.abs(acc[0] - acc[1]).max()))
    return err


def main():
    print(f"MJCF vs MjSpec model, n = 10: max|Δqacc| = {spec_agreement():.1e}")
    mp = MujocoPendulum()
    for method in ("forward", "rollout"):
        a = agreement(method=method, mp=mp)
        print(
            f"agreement [{method}]: max|Δθ̈| = {a['max_abs']:.2e} (max |θ̈| {a['max_acc']:.1f}),"
            f" max rel {a['max_rel']:.2e}, B={a['B']}"
        )
    for method in ("forward", "rollout"):
        tp = throughput(method=method, mp=mp)
        print(f"throughput [{method}]: " + ", ".join(f"B={k}: {v:,.0f}/s" for k, v in tp.items()))
    tp = numpy_throughput()
    print("throughput [numpy M⁻¹Q]: " + ", ".join(f"B={k}: {v:,.0f}/s" for k, v in tp.items()))
    mp.close()


if __name__ == "__main__":
    main()
