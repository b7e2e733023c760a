"""The .rxe VM: NXT instructions per second and CPU per simulated brick.

Side by side in one run:

- busy: a tight NXC loop, the VM given an unlimited budget (as fast as Python goes), in
  NXT instructions per second of CPU time, against the firmware's rate;
- busy at the firmware's pace: the same loop at the default budget (instructions per 1 ms
  tick), in CPU seconds per simulated second, i.e. the share of a core that keeps it in
  real time;
- echo, idle: programs/echo.rxe polling its ten inboxes with nothing to do, the brick
  advanced every ``--step`` ms as a bridge's polls would; CPU share of a core per brick;
- echo, busy: the same with a message into every inbox each 10 ms.

The firmware's rate is an estimate (research rxe.md §7): a 10,000-iteration NXC loop took
0.774 s on LEGO 1.29 (robootika.com, 2011); nbc compiles it into 10 instructions per
iteration, so about 129 instructions per millisecond.

    python -m bench.vm [--seconds 10] [--step 10]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from nxtfleet.bridge.protocol import encode_request
from nxtfleet.bridge.sim.brick import SimBrick
from nxtfleet.bridge.sim.clock import ManualClock
from nxtfleet.bridge.sim.vm import BUDGET, VM, nbc

PROGRAMS = Path(__file__).resolve().parent.parent / "programs"
FIRMWARE_LOOP_MS = 774  # 10,000 iterations on LEGO 1.29 (rxe.md §7)
LOOP = "task main() { long i; for (i = 0; i < 10000; i++) {} while (true) Wait(1000); }"
BUSY = "task main() { long i = 0; while (true) { i++; } }"


def brick_with(data: bytes, budget: int = BUDGET) -> tuple[SimBrick, ManualClock]:
    """A brick whose flash holds ``data`` as p.rxe, which it was just asked to run."""
    clock = ManualClock()
    brick = SimBrick("BENCH", clock=clock, program_start_delay=0, sleep_minutes=0,
                     programs={"p.rxe": data}, budget=budget)
    brick.handle(encode_request("start_program", reply=False, file_name="p.rxe"))
    return brick, clock


def vm_of(brick: SimBrick) -> VM:
    return brick.program.vm


def loop_run(data: bytes) -> tuple[int, int]:
    """(instructions, simulated ms) of the 10,000-iteration loop at the default budget."""
    brick, clock = brick_with(data)
    vm = vm_of(brick)
    while vm.runq or not vm.restq:
        clock.advance(0.01)
        brick.advance()
    return vm.executed, vm.tick - vm.start_tick


def fastest(data: bytes, instructions: int) -> dict[str, float]:
    """The busy loop with no budget: ``instructions`` in one tick, as fast as Python runs."""
    brick, clock = brick_with(data, budget=instructions)
    clock.advance(0.001)
    brick.advance()  # the first slice, after activation
    vm = vm_of(brick)
    before, cpu = vm.executed, time.process_time()
    clock.advance(0.001)
    brick.advance()
    return {"instructions": vm.executed - before, "cpu_s": time.process_time() - cpu}


def busy(data: bytes, seconds: float, budget: int) -> dict[str, float]:
    """Run the busy loop for ``seconds`` of simulated time: instructions and CPU."""
    brick, clock = brick_with(data, budget=budget)
    vm = vm_of(brick)
    cpu = time.process_time()
    for _ in range(round(seconds * 100)):
        clock.advance(0.01)
        brick.advance()
    return {"instructions": vm.executed, "cpu_s": time.process_time() - cpu, "sim_s": seconds}


def echo(seconds: float, step_ms: float, messages: bool) -> dict[str, float]:
    brick, clock = brick_with((PROGRAMS / "echo.rxe").read_bytes())
    vm = vm_of(brick)
    steps = round(seconds * 1000 / step_ms)
    per_message = max(1, round(10 / step_ms))
    sent = received = 0
    cpu = time.process_time()
    for n in range(steps):
        clock.advance(step_ms / 1000)
        brick.advance()
        if messages and n % per_message == 0:
            for k in range(10):
                brick.post(k, b"ping\0")
                sent += 1
            for k in range(10, 20):
                received += len(brick.mailboxes[k])
                brick.mailboxes[k].clear()
    cpu = time.process_time() - cpu
    return {"instructions": vm.executed, "cpu_s": cpu, "sim_s": seconds, "sent": sent,
            "received": received}


def main(argv: list[str] | None = None) -> list[dict[str, object]]:
    parser = argparse.ArgumentParser(prog="python -m bench.vm", description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per row")
    parser.add_argument("--step", type=float, default=10.0, help="ms between brick advances")
    parser.add_argument("--instructions", type=int, default=1_000_000,
                        help="instructions of the unlimited-budget row")
    args = parser.parse_args(argv)
    if nbc.find() is None:
        raise SystemExit(nbc.MISSING)
    loop, spin = nbc.compile_nxc(LOOP), nbc.compile_nxc(BUSY)
    executed, loop_ms = loop_run(loop)
    firmware_rate = executed / FIRMWARE_LOOP_MS  # instructions per ms on the brick
    fast = fastest(spin, args.instructions)
    paced = busy(spin, args.seconds, budget=BUDGET)
    idle = echo(args.seconds, args.step, messages=False)
    loaded = echo(args.seconds, args.step, messages=True)
    rows: list[dict[str, object]] = [
        {"row": "firmware 1.29 (estimate, rxe.md §7)", "instr_per_s": firmware_rate * 1000,
         "vs_firmware": 1.0, "core_share": None},
        {"row": "VM, busy loop, unlimited budget",
         "instr_per_s": fast["instructions"] / fast["cpu_s"],
         "vs_firmware": fast["instructions"] / fast["cpu_s"] / (firmware_rate * 1000),
         "core_share": None},
        {"row": f"VM, busy loop, {BUDGET} instr/ms",
         "instr_per_s": paced["instructions"] / paced["sim_s"],
         "vs_firmware": paced["instructions"] / paced["sim_s"] / (firmware_rate * 1000),
         "core_share": paced["cpu_s"] / paced["sim_s"]},
        {"row": f"echo.rxe idle, advanced every {args.step:g} ms",
         "instr_per_s": idle["instructions"] / idle["sim_s"], "vs_firmware": None,
         "core_share": idle["cpu_s"] / idle["sim_s"]},
        {"row": "echo.rxe, 10 messages per 10 ms",
         "instr_per_s": loaded["instructions"] / loaded["sim_s"], "vs_firmware": None,
         "core_share": loaded["cpu_s"] / loaded["sim_s"],
         "echoed": f"{loaded['received']}/{loaded['sent']}"},
    ]
    print(f"10,000-iteration loop: {executed / 10000:.1f} instructions per iteration, "
          f"{loop_ms} simulated ms at {BUDGET} instr/ms (brick: {FIRMWARE_LOOP_MS} ms)")
    print(f"{'':44} {'NXT instr/s':>12} {'x firmware':>11} {'core share':>11}")
    for r in rows:
        vs = "" if r["vs_firmware"] is None else f"{r['vs_firmware']:.2f}"
        share = "" if r["core_share"] is None else f"{100 * r['core_share']:.2f} %"
        extra = f"  echoed {r['echoed']}" if "echoed" in r else ""
        print(f"{r['row']:44} {r['instr_per_s']:12,.0f} {vs:>11} {share:>11}{extra}")
    return rows


if __name__ == "__main__":
    main()
