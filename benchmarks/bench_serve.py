"""Deployment path: server overhead, control-loop jitter while inference runs, end-to-end delay.

1. Server overhead: one observation answered by a direct in-process call (parse + predict, the
   server's own work) and by a policy server in another process over each transport on
   localhost (websocket: openpi's protocol; zmq: GR00T's endpoints), interleaved call by call;
   the ratio of medians. Client and server live in separate processes, as on a robot (in one
   process the client's receive thread and the inference thread contend for the GIL).
2. Control loop at 50 Hz for `--loop-seconds` while a policy server in *another process*
   answers every request (as deployed): tick lateness p50/p99/max, missed ticks, and the delay
   from taking an observation to publishing the first token of the chunk it produced.

usage: python benchmarks/bench_serve.py [--backbone toy|embedded] [--calls 40] [--loop-seconds 20]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from univlat.serve import schema as S
from univlat.serve.client import WebsocketPolicyClient
from univlat.serve.deploy import DeploymentLoop
from univlat.serve.gr00t_zmq import Gr00tZmqClient, Gr00tZmqServer
from univlat.serve.service import PolicyService
from univlat.serve.smoke import write_untrained_checkpoint
from univlat.serve.websocket_server import WebsocketPolicyServer
from univlat.tactile.layout import jq_garment


def observation(t: float, image_hw: tuple[int, int]) -> dict:
    rng = np.random.default_rng(0)
    obs = {S.PROMPT: "walk forward when touched on the back", S.TIMESTAMP: t,
           S.STATE: rng.normal(size=46).astype(np.float32)}
    for v in S.DEFAULT_VIEWS:
        obs[S.IMAGE + v] = rng.integers(0, 255, (*image_hw, 3), dtype=np.uint8)
    for d in jq_garment().devices:
        obs[S.TACTILE + d.name] = rng.integers(0, 60, (4, d.channels), dtype=np.uint8)
        obs[S.TACTILE_TIMES + d.name] = t - np.array([0.06, 0.04, 0.02, 0.0])
        obs[S.TACTILE_BASELINE + d.name] = np.full(d.channels, 10.0, np.float32)
    return obs


def serve_in_subprocess(ckpt: str, port_q, stop) -> None:
    torch.set_num_threads(1)
    service = PolicyService.from_checkpoint(ckpt)
    server = WebsocketPolicyServer(service, port=0).start()
    zmq_server = Gr00tZmqServer(service, port=0).start()
    port_q.put((server.port, zmq_server.port))
    stop.wait()
    server.stop()
    zmq_server.stop()


class NullSink:
    def send_token(self, token, frame_index):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backbone", default="toy", choices=["toy", "embedded"])
    ap.add_argument("--calls", type=int, default=40)
    ap.add_argument("--loop-seconds", type=float, default=20.0)
    ap.add_argument("--image", type=int, nargs=2, default=[64, 64], metavar=("H", "W"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    hw = tuple(args.image)
    tmp = Path(tempfile.mkdtemp())
    ckpt = write_untrained_checkpoint(tmp / "ck", backbone=args.backbone,
                                      image_size=64 if args.backbone == "embedded" else 32)
    service = PolicyService.from_checkpoint(ckpt)
    ctx = mp.get_context("spawn")
    port_q, stop = ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=serve_in_subprocess, args=(str(ckpt), port_q, stop))
    proc.start()
    ws_port, zmq_port = port_q.get(timeout=120)
    wsc, zc = WebsocketPolicyClient(port=ws_port), Gr00tZmqClient(port=zmq_port)
    times: dict[str, list[float]] = {"direct": [], "websocket": [], "zmq": []}
    calls = {"direct": service.infer, "websocket": wsc.infer, "zmq": zc.infer}
    for k in range(args.calls + 3):
        for name, call in calls.items():
            obs = observation(time.monotonic(), hw)
            t0 = time.perf_counter()
            out = call(obs)
            dt = time.perf_counter() - t0
            assert out["actions"].shape == (40, 64)
            if k >= 3:  # warm-up
                times[name].append(dt)
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    print(f"## server overhead ({args.backbone} backbone, tiny preset, {args.calls} calls each, "
          f"images {hw[0]}x{hw[1]} x 2 views)")
    print("| path | median ms | ratio to direct |")
    print("|---|---:|---:|")
    for k, v in med.items():
        print(f"| {k} | {v:.2f} | {v / med['direct']:.3f} |")
    zc.close()
    del calls, service  # the loop's process holds no model, as on the robot

    client = wsc
    loop = DeploymentLoop(client, lambda t: observation(t, hw), NullSink())
    stats = loop.run(args.loop_seconds).summary()
    stop.set()
    proc.join(timeout=30)
    print(f"\n## 50 Hz control loop for {args.loop_seconds:.0f} s, policy server in another "
          "process")
    print(f"ticks {stats['ticks']}, missed ticks {stats['missed_ticks']}, lateness p50 "
          f"{stats['lateness_ms_p50']:.3f} ms, p99 {stats['lateness_ms_p99']:.3f} ms, max "
          f"{stats['lateness_ms_max']:.3f} ms")
    print(f"requests {stats['requests']}, chunks accepted {stats['chunks_accepted']}, "
          f"rejected {stats['chunks_rejected']}; round trip p50 {stats['inference_ms_p50']:.1f} "
          f"ms; observation -> first token sent p50 {stats['first_token_delay_ms_p50']:.1f} ms, "
          f"max {stats['first_token_delay_ms_max']:.1f} ms; start index p50 "
          f"{stats['start_index_p50']:.0f}")


if __name__ == "__main__":
    main()
