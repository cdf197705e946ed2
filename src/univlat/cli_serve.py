"""`univlat serve`, `univlat deploy` and `univlat sim robot`: the deployment path."""

from __future__ import annotations

import argparse
import json
import logging
import os
import threading

from univlat.cli_viz import add_viz_options, live_viz_sink

log = logging.getLogger("univlat")


def _require_serve_extra() -> None:
    """The deployment commands need the `serve` extra; say so instead of a bare ImportError."""
    import importlib.util

    from univlat.config import ConfigError

    missing = [m for m in ("websockets", "zmq", "msgpack", "PIL")
               if importlib.util.find_spec(m) is None]
    if missing:
        raise ConfigError(f"missing {', '.join(missing)}: the deployment commands need the "
                          "'serve' extra (pip install -e '.[serve]')")


def cmd_serve(args: argparse.Namespace) -> int:
    _require_serve_extra()
    from univlat.cli_args import checkpoint_dir
    from univlat.serve.service import PolicyService
    from univlat.serve.websocket_server import WebsocketPolicyServer

    ckpt = checkpoint_dir(args.checkpoint)
    service = PolicyService.from_checkpoint(ckpt, device=args.device,
                                            views=tuple(args.views) if args.views else None,
                                            seed=args.seed,
                                            max_staleness_s=args.max_skin_age_ms / 1e3)
    max_bytes = int(args.max_request_mb * 2**20)
    api_key = args.api_key or os.environ.get("UNIVLAT_API_KEY") or None
    if args.host not in ("127.0.0.1", "localhost", "::1") and api_key is None:
        log.warning("serving on %s without an API key: anyone who reaches this port can drive "
                    "the robot's policy", args.host)
    zmq_server = None
    if args.zmq_port is not None:
        from univlat.serve.gr00t_zmq import Gr00tZmqServer

        zmq_server = Gr00tZmqServer(service, args.host, args.zmq_port, api_token=api_key,
                                    max_request_bytes=max_bytes).start()
    meta = service.metadata()
    log.info("loaded %s (variant %s, chunk %d x %d, tactile devices %s)", ckpt, meta["variant"],
             meta["action_horizon"], meta["action_dim"], list(meta["tactile_devices"]) or "none")
    try:
        WebsocketPolicyServer(service, args.host, args.port, api_key=api_key,
                              max_request_bytes=max_bytes, max_connections=args.max_connections,
                              health_checks={"zmq": zmq_server.healthy} if zmq_server else None
                              ).serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if zmq_server is not None:
            zmq_server.stop()
    return 0


def _bridge_thread(args: argparse.Namespace):
    from univlat.sim.env import SimSettings
    from univlat.sim.robot_bridge import BridgePorts, SimRobotBridge

    ports = BridgePorts(args.robot_host, args.action_port, args.state_port, args.skin_port,
                        args.camera_port)
    bridge = SimRobotBridge(args.sim, args.sim_seed, ports,
                            SimSettings(camera_size=args.camera_size))
    result: dict = {}
    stop = threading.Event()
    thread = threading.Thread(target=lambda: result.update(bridge.run(stop=stop)),
                              name="univlat-sim-robot", daemon=True)
    thread.start()
    return bridge, thread, stop, result


def _deploy_viz(args: argparse.Namespace):
    """The loop's rerun viewer factory (given the camera views), if --viz asked for one."""
    sink = live_viz_sink(args)
    if sink is None:
        return None
    from univlat.tactile.layout import load_layout
    from univlat.viz.live import DeployViz

    layout, name = load_layout(args.layout), f"deployment: {args.prompt or args.sim}"
    return lambda views: DeployViz(layout, views, sink, name=name)


def cmd_deploy(args: argparse.Namespace) -> int:
    _require_serve_extra()
    from univlat.config import ConfigError
    from univlat.serve.runner import DeploySettings, run_deployment
    from univlat.serve.scheduler import SchedulerSettings

    host, _, port = args.server.rpartition(":")
    if not port.isdigit():
        raise ConfigError(f"--server: expected HOST:PORT, got {args.server!r}")
    bridge = None
    if args.sim:
        bridge, thread, stop, result = _bridge_thread(args)
    prompt = args.prompt or (bridge.env.task.instruction if bridge else None)
    if not prompt:
        raise ConfigError("--prompt: the task instruction is required (or --sim TASK)")
    s = DeploySettings(
        prompt=prompt, server_host=host or "127.0.0.1", server_port=int(port),
        transport=args.transport,
        api_key=args.api_key or os.environ.get("UNIVLAT_API_KEY") or None,
        robot_host=args.robot_host, action_bind=args.action_bind,
        action_port=args.action_port, state_port=args.state_port,
        skin_port=args.skin_port, camera_port=args.camera_port,
        duration_s=args.duration, hands=args.hands, token_bound=args.token_bound,
        scheduler=SchedulerSettings(request_period_s=args.request_period,
                                    blend_steps=args.blend_steps,
                                    ensemble_decay=args.ensemble_decay, rtc=args.rtc),
        dry_run=args.dry_run, connect_timeout_s=args.connect_timeout,
        viz=_deploy_viz(args))
    try:
        stats = run_deployment(s, write=print,
                               until=(lambda: not thread.is_alive()) if bridge else None)
    except KeyboardInterrupt:
        print("interrupted: SONIC stop sent")
        return 130
    finally:
        if bridge is not None:
            stop.set()
            thread.join(timeout=30)
            bridge.close()
    print(json.dumps({"loop": stats.summary(), **({"sim": result} if bridge else {})},
                     indent=1, default=float))
    return 0


def cmd_sim_robot(args: argparse.Namespace) -> int:
    _require_serve_extra()
    from univlat.sim.env import SimSettings
    from univlat.sim.robot_bridge import BridgePorts, SimRobotBridge

    ports = BridgePorts(args.host, args.action_port, args.state_port, args.skin_port,
                        args.camera_port)
    results = []
    for k in range(args.episodes):
        bridge = SimRobotBridge(args.task, args.seed + k, ports,
                                SimSettings(camera_size=args.camera_size))
        log.info("episode %d/%d (%s, seed %d): instruction %r; waiting for motion tokens",
                 k + 1, args.episodes, args.task, args.seed + k, bridge.env.task.instruction)
        try:
            results.append(bridge.run())
        except KeyboardInterrupt:
            break
        finally:
            bridge.close()
        print(json.dumps(results[-1], default=float))
    return 0


def _ports(p: argparse.ArgumentParser) -> None:
    from univlat.serve.robot_streams import CAMERA_PORT, SKIN_PORT
    from univlat.serve.sonic import ACTION_PORT, STATE_PORT

    p.add_argument("--action-port", type=int, default=ACTION_PORT,
                   help="SONIC Protocol v4 (the client binds PUB here)")
    p.add_argument("--state-port", type=int, default=STATE_PORT, help="g1_debug state stream")
    p.add_argument("--skin-port", type=int, default=SKIN_PORT, help="skin frames (100 Hz)")
    p.add_argument("--camera-port", type=int, default=CAMERA_PORT, help="head camera (JPEG)")


def add_serve_commands(sub: argparse._SubParsersAction) -> None:
    from univlat.cli_args import TASK_NAMES, HelpFormatter, bounded_int, finite_float, size_arg
    from univlat.serve.validity import TOKEN_BOUND

    fmt = HelpFormatter
    s = sub.add_parser("serve", help="serve a checkpoint to robots (openpi websocket protocol; "
                       "optionally Isaac-GR00T ZeroMQ endpoints)", formatter_class=fmt)
    s.add_argument("--checkpoint", required=True, help="checkpoint or run directory")
    s.add_argument("--host", default="127.0.0.1", help="interface to bind (0.0.0.0: all)")
    s.add_argument("--port", type=bounded_int(0), default=8000, help="websocket port")
    s.add_argument("--zmq-port", type=bounded_int(0), default=None,
                   help="also serve GR00T's ZeroMQ endpoints here (SONIC's client uses 5550)")
    s.add_argument("--api-key", default=None, help="required from clients as 'Authorization: "
                   "Api-Key <key>' (default: $UNIVLAT_API_KEY, else none)")
    s.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    s.add_argument("--views", nargs="+", default=None,
                   help="camera views the observation must carry, in the trained order "
                   "(default: a GR00T checkpoint's modality config, else ego_view_left "
                   "ego_view_right)")
    s.add_argument("--seed", type=int, default=0, help="seed of the sampling noise")
    s.add_argument("--max-request-mb", type=finite_float(0.0, strict=True), default=8.0,
                   help="largest request served (two 640x480 views are ~1.8 MB)")
    s.add_argument("--max-connections", type=bounded_int(1), default=8,
                   help="open websocket connections at once (more get 503)")
    s.add_argument("--max-skin-age-ms", type=finite_float(0.0, strict=True), default=60.0,
                   help="refuse a request whose newest skin sample is older than this")
    s.set_defaults(func=cmd_serve)

    d = sub.add_parser("deploy", help="run the robot-side loop: observations -> policy server "
                       "-> 50 Hz motion tokens to SONIC (Protocol v4)", formatter_class=fmt)
    d.add_argument("--prompt", default=None, help="task instruction (default with --sim: the "
                   "task's)")
    d.add_argument("--server", default="127.0.0.1:8000", help="policy server HOST:PORT")
    d.add_argument("--transport", default="websocket", choices=["websocket", "zmq"],
                   help="openpi websocket protocol, or Isaac-GR00T's ZeroMQ endpoints")
    d.add_argument("--api-key", default=None, help="the server's key (default: "
                   "$UNIVLAT_API_KEY)")
    d.add_argument("--connect-timeout", type=finite_float(0.0, strict=True), default=30.0,
                   help="seconds to wait for the policy server")
    d.add_argument("--robot-host", default="127.0.0.1", help="where the robot's streams are")
    d.add_argument("--action-bind", default="127.0.0.1", help="interface to bind the SONIC "
                   "token publisher on (SONIC connects here; 0.0.0.0: all)")
    _ports(d)
    d.add_argument("--duration", type=finite_float(0.0, strict=True), default=None,
                   help="seconds (default: until Ctrl-C, or the end of the --sim episode)")
    d.add_argument("--dry-run", action="store_true", help="print each message instead of "
                   "publishing it to SONIC (observations are still read)")
    d.add_argument("--hands", default="zeros", choices=["zeros", "measured"],
                   help="the 14 hand entries of the proprio (the paper's G1 has no hands)")
    d.add_argument("--request-period", type=finite_float(0.0), default=0.4,
                   help="seconds after a consumed result before the next request")
    d.add_argument("--token-bound", type=finite_float(0.0, strict=True), default=TOKEN_BOUND,
                   help="validity check: reject chunks with any |token| above this")
    d.add_argument("--blend-steps", type=bounded_int(0), default=0, help="cross-fade ticks on "
                   "a chunk swap (0: hard swap, as deployed)")
    d.add_argument("--ensemble-decay", type=finite_float(0.0), default=0.0,
                   help="temporal ensembling weight decay per chunk age (0: off)")
    d.add_argument("--rtc", action="store_true", help="real-time chunking: the server inpaints "
                   "each new chunk onto the plan being played (off: as deployed)")
    d.add_argument("--sim", choices=TASK_NAMES, default=None, help="run the simulated G1 "
                   "behind the robot's streams in this process (one episode of TASK)")
    d.add_argument("--sim-seed", type=int, default=100_000, help="episode seed of --sim")
    d.add_argument("--camera-size", type=size_arg, default=(64, 64), metavar="HxW",
                   help="camera view size of --sim")
    add_viz_options(d)
    d.add_argument("--layout", default=None, help="--viz: the skin layout JSON the robot "
                   "wears (default: the JQ garment)")
    d.set_defaults(func=cmd_deploy)


def add_sim_robot_command(ssub: argparse._SubParsersAction) -> None:
    from univlat.cli_args import TASK_NAMES, HelpFormatter, bounded_int, size_arg

    r = ssub.add_parser("robot", help="the simulated G1 behind the real robot's streams (SONIC "
                        "v4 in; g1_debug, skin and camera out), in real time",
                        formatter_class=HelpFormatter)
    r.add_argument("--task", required=True, choices=TASK_NAMES, help="which task to run")
    r.add_argument("--seed", type=int, default=100_000, help="first episode seed")
    r.add_argument("--episodes", type=bounded_int(1), default=1, help="episodes in turn")
    r.add_argument("--host", default="127.0.0.1", help="interface to bind")
    _ports(r)
    r.add_argument("--camera-size", type=size_arg, default=(64, 64), metavar="HxW",
                   help="size of each camera view")
    r.set_defaults(func=cmd_sim_robot)
