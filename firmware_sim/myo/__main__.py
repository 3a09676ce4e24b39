"""``edge-sim-myo``: run a simulated Myo armband a central in another process can reach.

stdout contract (one line each, flushed, nothing else is printed on stdout; logs go to stderr):

- ``READY <hci spec>`` once a central can connect, e.g. ``READY tcp-server:127.0.0.1:40123``
  (with port 0 the chosen port is printed); the central opens the same spec with
  ``tcp-client:`` instead of ``tcp-server:``;
- ``STREAM-END <json>`` when a non-looping replay has streamed its last sample;
- ``STATS <json>`` at exit (SIGINT, SIGTERM, or after ``STREAM-END`` with ``--exit-at-end``).

The JSON holds the simulator's counters: ``sent`` (also ``sent_emg``/``sent_fv``/``sent_imu``),
``dropped`` (notifications withheld by the ``--drop`` fault, also split into
``dropped_emg``/``dropped_fv``/``dropped_imu``), ``dropped_detectable`` (those a client can
detect: a run of EMG drops modulo 4 once a later EMG notification was sent, every other drop
once two later notifications of its stream were sent on the same link; also
``dropped_detectable_emg``/``_fv``/``_imu``), ``dropped_undetectable`` (the others:
``dropped_head`` before a link's first notification of their stream, ``dropped_tail`` not
followed so before their link closed, and those not followed so yet), ``samples_streamed``,
``connections``, ``disconnections_forced``, ``commands`` (every command received, as
``name:payloadhex``), ``bad_commands``, ``att_refused`` (reads and writes answered Read/Write
Not Permitted, and write commands ignored), ``emg_mode``, ``imu_mode``, ``sleep_mode``,
``asleep``, ``deep_sleep`` (asleep by the deep_sleep command), ``wakes`` (woke on motion),
``stalled``, ``stream_ended``, ``max_lateness_ms`` (how late the pacing loop ever woke),
``max_jitter_ms`` (the largest delay the ``--jitter-ms`` fault added to a tick).
``--stats FILE`` writes the same JSON to FILE at exit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from edge.errors import GestureEdgeError
from firmware_sim.myo.peripheral import MyoSimulator, SimConfig, SimStats, stats_json


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="edge-sim-myo", description="Simulated Myo armband (bumble GATT peripheral)."
    )
    ap.add_argument("--replay", default="synthetic",
                    help="a .dat recording, a .toml script, or 'synthetic' (default)")
    ap.add_argument("--hci", default="tcp-server:127.0.0.1:0",
                    help="HCI transport served to the central (default tcp-server:127.0.0.1:0)")
    ap.add_argument("--loop", action="store_true", help="repeat the replay instead of stopping")
    ap.add_argument("--drop", type=float, default=0.0,
                    help="fraction of notifications not sent (seeded), e.g. 0.05")
    ap.add_argument("--disconnect-after", type=float, default=None, metavar="S",
                    help="drop the link once, S seconds after streaming started")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="uniform arrival jitter, ms")
    ap.add_argument("--stall-after", type=float, default=None, metavar="S",
                    help="stop responding S seconds after streaming started")
    ap.add_argument("--sleep-after", type=float, default=30.0, metavar="S",
                    help="sleep after S seconds without motion unless never-sleep (default 30)")
    ap.add_argument("--move-after", type=float, default=None, metavar="S",
                    help="the still arm starts moving S seconds after power-on: a sleeping "
                         "armband wakes and advertises again (default: never moves)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default="Myo", help="advertised name (default Myo)")
    ap.add_argument("--address", default="C4:EF:50:4D:79:6F", help="device address")
    ap.add_argument("--stats", type=Path, default=None, help="write the final JSON stats here")
    ap.add_argument("--exit-at-end", action="store_true",
                    help="exit once a non-looping replay has ended")
    ap.add_argument("-v", "--verbose", action="store_true", help="log to stderr")
    return ap


async def _serve(args: argparse.Namespace) -> dict[str, Any]:
    config = SimConfig(
        replay=args.replay, loop=args.loop, seed=args.seed, drop=args.drop,
        disconnect_after_s=args.disconnect_after, jitter_ms=args.jitter_ms,
        stall_after_s=args.stall_after, sleep_after_s=args.sleep_after,
        move_after_s=args.move_after,
        name=args.name, address=args.address,
    )
    sim = MyoSimulator(config)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    def on_end(_stats: SimStats) -> None:
        print(f"STREAM-END {stats_json(sim.stats_dict())}", flush=True)
        if args.exit_at_end:
            stop.set()

    sim.on_stream_end = on_end
    await sim.power_on()
    served = await sim.serve_hci(args.hci)
    print(f"READY {served}", flush=True)
    await stop.wait()
    await sim.close()
    return sim.stats_dict()


def main(argv: list[str] | None = None) -> int:
    """Run until SIGINT/SIGTERM (or the end of the replay with --exit-at-end)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        stream=sys.stderr, format="%(asctime)s %(name)s %(message)s")
    try:
        stats = asyncio.run(_serve(args))
    except GestureEdgeError as exc:
        print(f"edge-sim-myo: {exc}", file=sys.stderr)
        return 2
    line = stats_json(stats)
    print(f"STATS {line}", flush=True)
    if args.stats is not None:
        args.stats.write_text(json.dumps(json.loads(line), indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
