"""What each stage of the closed loop costs, per rollout and call, as XLA compiles it.

    python benchmarks/stage_costs.py [--batch 2048] [--calls 1000] [--repeats 7]
                                     [--controller comb_dc] [--out results/stage_costs.json]

Each stage is timed alone: a `lax.scan` of `--calls` calls of it, vmapped over `--batch`
rollouts on one CPU device, compiled with the options every dcjax program uses
(`runner.compiler_options`), its inputs a real initial carry of the Crazyflie flying the
figure-∞ (`closed_loop.setup`). The call index perturbs each call (or moves the slot a read
takes), so XLA cannot hoist the work out of the loop, and every output is summed over the
calls, so none of it is dead code. Prints a Markdown table (best and median of the repeats,
and the cost per physics step at each stage's rate in the Crazyflie loop) and writes it as
JSON. docs/benchmarks.md reads its stage table from this script. The stages alone
sum to more than the loop costs: in the loop XLA fuses across them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time


def _stages(vehicle, ctrl, traj, carry, consts, loops, dt):
    """{name: (call(k, state) -> (state, outputs), calls per physics step at its rate)} for one
    rollout's leaves; `state` is the force line, which only the push changes."""
    import jax.numpy as jnp

    from dcjax.model.attitude import attitude_control
    from dcjax.model.delay import delay_line_push, delay_line_read
    from dcjax.model.dynamics import rk4_step
    from dcjax.model.flatness import flat_outputs
    from dcjax.model.mixer import mix
    from dcjax.model.motors import switched_motor_response
    from dcjax.model.position import position_control
    from dcjax.model.rate import rate_control
    from dcjax.model.trajectory import evaluate, position
    from dcjax.model.vehicle import wrench_from_thrusts

    dt_mix, dt_pos = loops.dt_mixer, loops.dt_position
    per_attitude = 1.0 / (loops.steps_per_mixer * loops.mixers_per_attitude)
    per_mixer = 1.0 / loops.steps_per_mixer
    per_position = per_attitude / loops.attitudes_per_position

    def eps(k):
        return k.astype(carry.eta.dtype) * 1e-6

    def physics(k):
        u = carry.motor_command + eps(k)

        def wrench_at(stage):
            w = wrench_from_thrusts(vehicle, switched_motor_response(carry.eta, u, u,
                                                                     consts.decays[stage]))
            return w[0], w[1:]

        return rk4_step(vehicle, carry.body, wrench_at, dt)

    def tracking(k):
        return jnp.sum((position(traj, eps(k)) - carry.body.pos) ** 2)

    def attitude(k):
        cmd = attitude_control(carry.force_line[0] + eps(k), carry.body)
        return cmd

    def rate_and_mixer(k):
        torque, rs = rate_control(vehicle, ctrl, carry.command, carry.body.omega_b + eps(k),
                                  carry.rate_state, dt_mix)
        u, _ = mix(ctrl, carry.command, carry.body.quat, torque, consts.alloc_inv,
                   consts.eta_max, carry.mixer_state, dt_mix)
        return u, rs

    def position_loop(k):
        packet, ps = position_control(vehicle, ctrl, evaluate(traj, eps(k)), carry.body,
                                      carry.position_state, dt_pos)
        return packet, ps

    def flatness(k):
        _, omega, omega_dot, thrust = flat_outputs(evaluate(traj, eps(k)))
        return omega, omega_dot, thrust

    def force_push(k, line):
        # the line is carried through the calls, as in the closed loop, so it can be written
        # in place
        return delay_line_push(line, k, carry.force_line[1] + eps(k)), ()

    def force_read(k):       # the tick k moves the slot read, so nothing is hoisted
        return delay_line_read(carry.force_line, k, consts.delay_f,
                               loops.attitudes_per_position)

    def motor_read(k):
        return delay_line_read(carry.motor_line, k, consts.delay_eta, loops.steps_per_mixer)

    def stateless(call):
        return lambda k, state: (state, call(k))

    return {
        "physics step (RK4, the motors' lag inside it)": (stateless(physics), 1.0),
        "tracking error (p_d(t) and the squared error)": (stateless(tracking), 1.0),
        "attitude loop": (stateless(attitude), per_attitude),
        "rate loop + mixer": (stateless(rate_and_mixer), per_mixer),
        "position loop (with the flatness map)": (stateless(position_loop), per_position),
        "  of it: the flatness map with the reference": (stateless(flatness), None),
        "force line: push": (force_push, per_position),
        "force line: read": (stateless(force_read), per_attitude),
        "motor line: read": (stateless(motor_read), 1.0),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=2048, help="rollouts per call")
    parser.add_argument("--calls", type=int, default=1000, help="calls per timed scan")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--controller", default="comb_dc")
    parser.add_argument("--out", default="results/stage_costs.json")
    args = parser.parse_args(argv)
    for flag in ("batch", "calls", "repeats"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag} must be >= 1, got {getattr(args, flag)}")

    import jax
    import jax.numpy as jnp

    from dcjax.commands.bench import bench_inputs
    from dcjax.model.vehicle import crazyflie
    from dcjax.sim import runner
    from dcjax.sim.clock import SimConfig, loop_structure
    from dcjax.sim.closed_loop import setup

    config = SimConfig(duration=1.0)
    loops = loop_structure(crazyflie(), config)
    device = jax.devices()[:1]
    vehicles, ctrls, trajs = bench_inputs(args.batch, "float32", args.controller)
    carries, consts = jax.jit(jax.vmap(lambda v, c, t: setup(v, c, t, config)[1:]))(
        vehicles, ctrls, trajs)
    inputs = (vehicles, ctrls, trajs, carries, consts)
    first = jax.tree.map(lambda x: x[0], inputs)
    rates = {name: per_step for name, (_, per_step) in
             _stages(*first, loops, config.dt).items()}

    def program(name):
        def one(v, c, t, carry, const):
            call, _ = _stages(v, c, t, carry, const, loops, config.dt)[name]
            state = carry.force_line   # carried through the calls (only the push uses it)

            def body(acc, k):
                # every output is accumulated, so none of the stage's work is dead code
                state, out = call(k, acc[0])
                return (state, jax.tree.map(jnp.add, acc[1], out)), None

            zero = jax.tree.map(jnp.zeros_like, jax.eval_shape(call, jnp.int32(0), state)[1])
            return jax.lax.scan(body, (state, zero), jnp.arange(args.calls))[0]

        return jax.jit(jax.vmap(one), compiler_options=runner.compiler_options(device))

    programs = {name: program(name).lower(*inputs).compile() for name in rates}
    for p in programs.values():
        jax.block_until_ready(p(*inputs))
    times = {name: [] for name in rates}
    for _ in range(args.repeats):
        for name, p in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(p(*inputs))
            times[name].append((time.perf_counter() - t0) / (args.batch * args.calls) * 1e9)

    rows = [{"stage": name.strip(), "ns_per_call_best": min(t), "ns_per_call_median":
             statistics.median(t), "calls_per_physics_step": rates[name],
             "ns_per_physics_step": None if rates[name] is None else min(t) * rates[name]}
            for name, t in times.items()]
    total = sum(r["ns_per_physics_step"] for r in rows if r["ns_per_physics_step"] is not None)
    print(f"Stage costs, {args.controller}, batch {args.batch} on one CPU device, "
          f"{args.calls} calls, best / median of {args.repeats}:\n")
    print("| stage | ns per call (best / median) | ns per physics step |")
    print("|---|---|---|")
    for name, r in zip(rates, rows):
        per_step = "" if r["ns_per_physics_step"] is None else f"{r['ns_per_physics_step']:.1f}"
        print(f"| {name} | {r['ns_per_call_best']:.1f} / {r['ns_per_call_median']:.1f} | "
              f"{per_step} |")
    print(f"| sum | | {total:.1f} |")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"controller": args.controller, "batch": args.batch, "calls": args.calls,
                   "repeats": args.repeats, "device": str(device[0]), "stages": rows,
                   "ns_per_physics_step_sum": total}, f, indent=2)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
