"""Camera-frame throughput of ``envs.cameras`` (3 x 84x84 RGB by default) vs env batch size.

Uses the ``saucepan_to_hob`` task's model if ``envs.make`` provides it, else a stand-in scene of
30 primitive geoms (floor, counter, hob, saucepan, a capsule-and-box bimanual robot) with the
three cameras head / left_wrist / right_wrist. Each env gets its own pose (the task's reset, or
random arm joints, base and pan), so the rays differ per env. Compile time is measured apart
from the timed calls.

Quick CPU check:
    JAX_PLATFORMS=cpu .venv/bin/python -m experiments.bench.render_throughput --batch 2 4 \
        --iters 2 --out /tmp/render_cpu.json
GPU run (the default batches):
    python -m experiments.bench.render_throughput
Writes a JSON with device, jax version, date, command and per-batch frames/s and
env-steps/s-equivalent (= frames/s / cameras).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.cameras import CameraConfig, make_batch_renderer

CAMS = ("head", "left_wrist", "right_wrist")


def fallback_xml() -> str:
    """A stand-in for the saucepan_to_hob scene: 30 primitive geoms, 3 cameras, 9 joints."""
    arm = []
    for side, y in (("left", 0.22), ("right", -0.22)):
        arm.append(f"""
      <body name="{side}_shoulder" pos="0 {y} 0.55">
        <joint name="{side}_sh" type="hinge" axis="0 1 0" range="-2 2"/>
        <geom type="sphere" size="0.06" rgba="0.3 0.3 0.35 1"/>
        <geom type="capsule" fromto="0 0 0 0.28 0 0" size="0.045" rgba="0.75 0.75 0.78 1"/>
        <body name="{side}_elbow" pos="0.28 0 0">
          <joint name="{side}_el" type="hinge" axis="0 1 0" range="-2 2"/>
          <geom type="sphere" size="0.05" rgba="0.3 0.3 0.35 1"/>
          <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.04" rgba="0.75 0.75 0.78 1"/>
          <body name="{side}_hand" pos="0.25 0 0">
            <joint name="{side}_wr" type="hinge" axis="1 0 0" range="-3 3"/>
            <geom type="box" size="0.03 0.05 0.03" rgba="0.2 0.2 0.22 1"/>
            <geom type="box" pos="0.06 0.035 0" size="0.03 0.008 0.02" rgba="0.1 0.1 0.1 1"/>
            <geom type="box" pos="0.06 -0.035 0" size="0.03 0.008 0.02" rgba="0.1 0.1 0.1 1"/>
            <camera name="{side}_wrist" pos="-0.02 0 0.06" xyaxes="0 -1 0 0.3 0 1" fovy="70"/>
          </body>
        </body>
      </body>""")
    return f"""
<mujoco model="render_bench_fallback">
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <material name="steel" rgba="0.6 0.62 0.65 1"/>
    <material name="wood" rgba="0.55 0.4 0.25 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" rgba="0.35 0.35 0.4 1"/>
    <geom name="wall" type="box" pos="1.6 0 1" size="0.02 2 1" rgba="0.85 0.85 0.8 1"/>
    <geom name="counter" type="box" pos="0.9 0 0.45" size="0.3 0.8 0.45" material="wood"/>
    <geom name="top" type="box" pos="0.9 0 0.91" size="0.32 0.82 0.01" rgba="0.9 0.9 0.9 1"/>
    <geom name="hob" type="box" pos="0.9 -0.3 0.925" size="0.2 0.2 0.005" rgba="0.05 0.05 0.05 1"/>
    <geom name="ring1" type="cylinder" pos="0.85 -0.35 0.931" size="0.07 0.001"
          rgba="0.6 0.1 0.1 1"/>
    <geom name="ring2" type="cylinder" pos="0.95 -0.25 0.931" size="0.06 0.001"
          rgba="0.6 0.1 0.1 1"/>
    <body name="pan" pos="0.85 0.3 0.95">
      <freejoint/>
      <geom type="box" size="0.1 0.1 0.005" material="steel"/>
      <geom type="box" pos="0.1 0 0.04" size="0.005 0.1 0.04" material="steel"/>
      <geom type="box" pos="-0.1 0 0.04" size="0.005 0.1 0.04" material="steel"/>
      <geom type="box" pos="0 0.1 0.04" size="0.1 0.005 0.04" material="steel"/>
      <geom type="box" pos="0 -0.1 0.04" size="0.1 0.005 0.04" material="steel"/>
      <geom type="capsule" fromto="-0.1 0 0.06 -0.28 0 0.07" size="0.012" rgba="0.1 0.1 0.1 1"/>
    </body>
    <body name="base" pos="0 0 0.4">
      <joint name="base_x" type="slide" axis="1 0 0"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.25 0.3 0.15" rgba="0.25 0.25 0.3 1"/>
      <geom type="capsule" fromto="0 0 0.15 0 0 0.55" size="0.12" rgba="0.8 0.8 0.82 1"/>
      <geom type="sphere" pos="0 0 0.75" size="0.1" rgba="0.8 0.8 0.82 1"/>
      <camera name="head" pos="0.12 0 0.78" xyaxes="0 -1 0 0.6 0 0.8" fovy="60"/>
      {"".join(arm)}
    </body>
  </worldbody>
</mujoco>"""


def load_scene() -> tuple[str, mujoco.MjModel, mjx.Model, object | None]:
    """(scene name, mj_model, mjx_model, env or None)."""
    try:
        import envs  # noqa: PLC0415

        make = getattr(envs, "make", None)
        if make is None:
            from envs.registry import make  # noqa: PLC0415
        env = make("saucepan_to_hob", obs="state")
        mj_model = next(v for v in vars(env).values() if isinstance(v, mujoco.MjModel))
        mjx_model = next((v for v in vars(env).values() if isinstance(v, mjx.Model)), None)
        if mjx_model is None:
            mjx_model = mjx.put_model(mj_model)
        return "saucepan_to_hob", mj_model, mjx_model, env
    except Exception as e:  # noqa: BLE001 - any failure means: use the stand-in
        print(f"[render_throughput] saucepan_to_hob unavailable ({type(e).__name__}: {e}); "
              "using the fallback scene", file=sys.stderr)
    mj_model = mujoco.MjModel.from_xml_string(fallback_xml())
    return "fallback", mj_model, mjx.put_model(mj_model), None


def batch_data(mj_model, mjx_model, env, batch: int, key: jax.Array):
    """A batch of mjx.Data with kinematics, each env in its own random pose."""
    if env is not None:
        data = jax.jit(jax.vmap(lambda k: env.reset(k).data))(jax.random.split(key, batch))
    else:
        q0 = jnp.asarray(mj_model.qpos0)
        noise = 0.3 * jax.random.normal(key, (batch, mj_model.nq))
        # keep the free joint's quaternion (pan, qpos[2:9] here) valid: perturb its position only
        free = np.zeros(mj_model.nq, bool)
        for j in range(mj_model.njnt):
            if mj_model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                free[mj_model.jnt_qposadr[j] + 3 : mj_model.jnt_qposadr[j] + 7] = True
        noise = jnp.where(jnp.asarray(free), 0.0, noise)
        d0 = mjx.make_data(mjx_model)

        def one(dq):
            d = mjx.kinematics(mjx_model, d0.replace(qpos=q0 + dq))
            return mjx.camlight(mjx_model, mjx.com_pos(mjx_model, d))

        data = jax.jit(jax.vmap(one))(noise)
    return jax.block_until_ready(data)


def time_variant(render, data_all, batches, n_cams, iters, pixels) -> list[dict]:
    """Compile (timed apart) and time ``render`` at each batch size; errors (e.g. out of memory)
    are recorded in the row and the next batch size is tried."""
    rows = []
    for b in batches:
        data = jax.tree.map(lambda x: x[:b], data_all)
        try:
            t0 = time.perf_counter()
            compiled = render.lower(data).compile()
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(data))  # warm-up
            first_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(iters):
                out = compiled(data)
            jax.block_until_ready(out)
            dt = (time.perf_counter() - t0) / iters
            del out, compiled
        except Exception as e:  # noqa: BLE001 - record and go on (OOM at large batch, say)
            rows.append(dict(batch=b, error=f"{type(e).__name__}: {str(e)[:300]}"))
            print(f"batch {b:6d}: FAILED {type(e).__name__}: {str(e)[:200]}", flush=True)
            continue
        frames = b * n_cams / dt
        rows.append(dict(batch=b, compile_s=round(compile_s, 3), first_call_s=round(first_s, 4),
                         seconds_per_call=dt, frames_per_s=frames, env_steps_per_s=frames / n_cams,
                         rays_per_s=frames * pixels))
        print(f"batch {b:6d}: compile {compile_s:6.2f}s  {dt * 1e3:9.3f} ms/call  "
              f"{frames:12,.0f} frames/s  {frames / n_cams:12,.0f} env-steps/s", flush=True)
    return rows


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024, 2048, 4096])
    p.add_argument("--height", type=int, default=84)
    p.add_argument("--width", type=int, default=84)
    p.add_argument("--backend", nargs="+", default=["fused"], choices=["fused", "mjx"],
                   help="one timed run per backend x env-chunk")
    p.add_argument("--env-chunk", type=int, nargs="+", default=[0], help="0: no chunking")
    p.add_argument("--iters", type=int, default=10, help="timed calls per batch size")
    p.add_argument("--scene", default="auto", choices=["auto", "fallback"])
    p.add_argument("--out", default="experiments/results/render_throughput.json")
    p.add_argument("--append", action="store_true", help="add to the runs already in --out")
    args = p.parse_args(argv)

    if args.scene == "fallback":
        mj_model = mujoco.MjModel.from_xml_string(fallback_xml())
        scene, mjx_model, env = "fallback", mjx.put_model(mj_model), None
    else:
        scene, mj_model, mjx_model, env = load_scene()
    names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
    cams = CAMS if all(c in names for c in CAMS) else tuple(names[:3])
    from envs.cameras import _type_groups, _visible_geoms  # noqa: PLC0415 (for the report only)

    vis = _visible_geoms(mj_model, CameraConfig().geomgroup)
    by_type = {int(c): int(len(i)) for c, i in _type_groups(mj_model, vis)}
    dev = jax.devices()[0]
    print(f"scene={scene} ngeom={mj_model.ngeom} visible={len(vis)} by_type={by_type} cams={cams} "
          f"{args.height}x{args.width} device={dev.device_kind}", flush=True)
    t0 = time.perf_counter()
    data_all = batch_data(mj_model, mjx_model, env, max(args.batch), jax.random.key(0))
    print(f"batch of data made in {time.perf_counter() - t0:.1f}s", flush=True)

    common = dict(
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        command="python -m experiments.bench.render_throughput "
        + " ".join(sys.argv[1:] if argv is None else argv),
        device=f"{dev.platform}: {dev.device_kind}", host=platform.node(), cpu_count=os.cpu_count(),
        jax_version=jax.__version__, mujoco_version=mujoco.__version__,
        scene=scene, ngeom=int(mj_model.ngeom), visible_geoms=int(len(vis)),
        visible_by_type={mujoco.mjtGeom(c).name if c >= 0 else "aabb": n
                         for c, n in by_type.items()},
        cameras=list(cams), height=args.height, width=args.width, iters=args.iters,
    )
    new_runs = []
    for backend in args.backend:
        for chunk in args.env_chunk:
            cfg = CameraConfig(names=cams, height=args.height, width=args.width, backend=backend,
                               env_chunk=chunk or None)
            print(f"-- backend={backend} env_chunk={chunk or None}", flush=True)
            render = jax.jit(make_batch_renderer(mj_model, mjx_model, cfg))
            rows = time_variant(render, data_all, args.batch, len(cams), args.iters,
                                args.height * args.width)
            new_runs.append(dict(common, backend=backend, env_chunk=chunk or None, results=rows))
    doc = {"runs": []}
    if args.append and os.path.exists(args.out):
        with open(args.out) as f:
            doc = json.load(f)  # keep its other keys (notes)
    doc["runs"] = doc.get("runs", []) + new_runs
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {args.out}")
    return {"runs": new_runs}


if __name__ == "__main__":
    main()
