"""CLI commands of the service shells: serve, run, router, certs, echo."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

STAGES = ("source", "cueing", "kinematics", "api", "control")


def _setup_logging(stage: str) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {stage:>10} %(levelname)s %(message)s")


def _cfg(args: argparse.Namespace):
    from atlas_cueing.cli_common import load_cli_config

    return load_cli_config(args.config)


def _envelope(args: argparse.Namespace, state: Path):
    """The install's machine envelope (``--envelope``, $ATLAS_CUEING_ENVELOPE,
    ``<state>/envelope.yaml``, the embedded default), ``--allow-remote-api`` applied; made
    this process's envelope, so that every live change a stage takes is checked against it."""
    from atlas_cueing.envelope import envelope_path, resolve_envelope, set_process_envelope

    env = resolve_envelope(args.envelope, state)
    if args.allow_remote_api:
        env = env.model_copy(update={"allow_remote_api": True})
    set_process_envelope(env)
    return env, envelope_path(args.envelope, state)


def _checked(cfg, env, config_path: Path | None, state: Path):
    """``cfg`` if it lies in the envelope with its paths and host confined; else ConfigError (exit 2)."""
    from atlas_cueing.envelope import check_config

    where = config_path.parent if config_path is not None else None
    return check_config(cfg, env.confined(state, where), str(config_path or "the embedded default config"))


def cmd_serve(args: argparse.Namespace) -> int:
    _setup_logging(args.stage)
    from .runner import default_state_dir

    state = Path(args.state_dir) if args.state_dir else default_state_dir()
    env, _ = _envelope(args, state)
    cfg = _checked(_cfg(args), env, Path(args.config) if args.config else None, state)
    if args.source_file:
        cfg = cfg.model_copy(update={"source": cfg.source.model_copy(update={"kind": "replay",
                                                                             "replay_file": args.source_file})})
    if args.fast:
        cfg = cfg.model_copy(update={"source": cfg.source.model_copy(update={"realtime": False})})
    # A single stage listens only where told: zenoh.listen is the endpoint of `run`, which
    # this stage connects to (zenoh.connect) like any other client.
    kw = {"listen": args.zenoh_listen or [], "connect": args.zenoh_connect}
    from .stage import Stage

    stage: Stage
    if args.stage == "source" and cfg.source.kind == "external":
        from atlas_cueing.cli_common import UsageError

        raise UsageError("serve source: source.kind is 'external': an outside program publishes vehicle/state "
                         "(atlas_cueing_services.publisher); there is no source stage to serve")
    if args.stage == "source" and cfg.source.kind == "flightgear":
        from .fgsource import FlightGearStage

        stage = FlightGearStage(cfg, state_dir=Path(args.state_dir) if args.state_dir else None, **kw)
    elif args.stage == "source":
        from .source import SourceStage

        stage = SourceStage(cfg, state_dir=Path(args.state_dir) if args.state_dir else None, **kw)
    elif args.stage == "cueing":
        from .cueing import CueingStage

        stage = CueingStage(cfg, **kw)
    elif args.stage == "kinematics":
        from .kinematics import KinematicsStage

        stage = KinematicsStage(cfg, state_dir=Path(args.state_dir) if args.state_dir else None, **kw)
    elif args.stage == "control":
        from .control import ControlProcess

        control = ControlProcess(cfg, state_dir=Path(args.state_dir) if args.state_dir else None, **kw)
        if args.duration is not None:
            import threading

            threading.Timer(args.duration, control.stop_event.set).start()
        return control.serve()
    else:
        from .api_stage import ApiStage

        if not args.config:
            from atlas_cueing.cli_common import UsageError

            raise UsageError("serve api: needs --config FILE (the file it persists accepted revisions to)")
        stage = ApiStage(cfg, Path(args.config), state, port=args.api_port, envelope=env, **kw)
    if args.duration is not None:
        import threading

        threading.Timer(args.duration, stage.stop_event.set).start()
    return stage.serve()


def cmd_run(args: argparse.Namespace) -> int:
    _setup_logging("run")
    from atlas_cueing.cli_common import UsageError
    from atlas_cueing.config import load_config

    from .api import TOKEN_ENV, resolve_token
    from .runner import EndpointBusyError, Supervisor, check_free, default_state_dir

    state = Path(args.state_dir) if args.state_dir else default_state_dir()
    state.mkdir(parents=True, exist_ok=True)
    if args.config:
        config_path = Path(args.config)
    else:  # the embedded default, kept in the state directory so that accepted changes persist
        config_path = state / "platform.yaml"
        if not config_path.exists():
            import shutil

            from atlas_cueing.config import DEFAULT_CONFIG_PATH

            shutil.copyfile(DEFAULT_CONFIG_PATH, config_path)
    from atlas_cueing.envelope import ENVELOPE_ENV

    env, env_path = _envelope(args, state)
    cfg = _checked(load_config(config_path), env, config_path, state)
    if args.zenoh_listen:
        from pydantic import ValidationError

        try:
            zc = cfg.zenoh.model_validate({**cfg.zenoh.model_dump(), "listen": args.zenoh_listen})
        except ValidationError as err:
            raise UsageError(f"--zenoh-listen: {err.errors()[0]['msg'].removeprefix('Value error, ')}") from None
        cfg = cfg.model_copy(update={"zenoh": zc})
    try:  # before anything starts: a second run on this machine stops here
        check_free(cfg.zenoh.listen, cfg.source.udp_listen if cfg.source.kind == "flightgear" else None)
    except EndpointBusyError as err:
        raise UsageError(str(err)) from None
    port = cfg.api.port if args.api_port is None else args.api_port
    public = ", ".join(cfg.zenoh.listen) or "(none: zenoh.listen is empty)"
    source = {"flightgear": f"flightgear udp {cfg.source.udp_listen}",
              "external": "external (publish atlas/" + cfg.platform_id + "/vehicle/state)"}.get(
        cfg.source.kind, cfg.source.kind)
    print(f"atlas-cueing: platform {cfg.platform_id} on zenoh {public}; source {source}; "
          f"API http://{cfg.api.host}:{port}; config {config_path}; state in {state}", flush=True)
    token = resolve_token(cfg, state)
    os.environ[ENVELOPE_ENV] = str(env_path.resolve())  # every child checks against the same envelope
    remote = ["--allow-remote-api"] if args.allow_remote_api else []
    extra = {st: list(remote) for st in STAGES}
    extra["api"] += ["--api-port", str(port)]
    try:
        sup = Supervisor(cfg, config_path, state, record_dir=Path(args.record) if args.record else None,
                         extra_args=extra, child_env={"api": {TOKEN_ENV: token}})  # the api's alone
    except EndpointBusyError as err:
        raise UsageError(str(err)) from None
    return sup.run(args.duration)


def cmd_router(args: argparse.Namespace) -> int:
    from atlas_cueing.cli_common import UsageError

    from .router import run_router

    zc = _cfg(args).zenoh
    for e in [*(args.listen or []), *(args.connect or [])]:
        if e.startswith("tls/") and zc.tls is None:
            raise UsageError(f"router: {e} needs zenoh.tls in the config (atlas-cueing certs DIR; docs/deploy.md)")
    return run_router(zc, args.listen or ["tcp/127.0.0.1:7447"], args.connect)


def cmd_certs(args: argparse.Namespace) -> int:
    from .certs import cmd_certs as run

    return run(args)


def cmd_echo(args: argparse.Namespace) -> int:
    from .echo import run_echo

    cfg = _cfg(args)
    return run_echo(cfg.zenoh, args.key_expr, args.count, args.json, listen=args.zenoh_listen or [],
                    connect=args.zenoh_connect or None, timeout_s=args.timeout)


def _envelope_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--envelope", default=None, metavar="FILE",
                   help="the machine envelope (default: $ATLAS_CUEING_ENVELOPE, else <state-dir>/envelope.yaml, "
                        "else the embedded default); every config is refused beyond it")
    p.add_argument("--allow-remote-api", action="store_true",
                   help="let api.host be other than loopback (the API itself can never allow this)")


def _zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="listen on this endpoint (repeatable; overrides zenoh.listen)")
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="connect to this endpoint (repeatable; overrides zenoh.connect)")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The service commands, added to the core's parser; ``bench`` gains the pipeline."""
    from .bench_pipeline import bench_pipeline

    sub.choices["bench"].set_defaults(pipeline_bench=bench_pipeline)

    s = sub.add_parser("serve", help="run one stage (control: cueing and kinematics in one process)")
    s.add_argument("stage", choices=STAGES)
    s.add_argument("--config")
    s.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    s.add_argument("--state-dir", default=None)
    s.add_argument("--source-file", default=None, help="source: replay this vehicle CSV instead of JSBSim")
    s.add_argument("--fast", action="store_true", help="source: as fast as possible instead of real time")
    s.add_argument("--api-port", type=int, default=None, help="api: port (overrides api.port)")
    _envelope_args(s)
    _zenoh_args(s)
    s.set_defaults(func=cmd_serve)

    r = sub.add_parser("run", help="the main job: every stage on loopback, supervised, with a live status")
    r.add_argument("--config")
    r.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    r.add_argument("--record", default=None, metavar="DIR", help="write each stream to a CSV in DIR")
    r.add_argument("--state-dir", default=None)
    r.add_argument("--api-port", type=int, default=None, help="port of the configuration API (default api.port)")
    _envelope_args(r)
    r.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="the platform's public zenoh endpoint (repeatable; overrides zenoh.listen, "
                        "default tcp/127.0.0.1:7447)")
    r.set_defaults(func=cmd_run)

    ro = sub.add_parser("router", help="a zenoh router (zenoh's own router mode), for setups across hosts")
    ro.add_argument("--config")
    ro.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="default tcp/127.0.0.1:7447; across hosts tls/0.0.0.0:7447 with zenoh.tls set")
    ro.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                    help="another router (another site's) to link with (repeatable)")
    ro.set_defaults(func=cmd_router)

    c = sub.add_parser("certs", help="make a small CA and one TLS certificate per stage (openssl) in DIR")
    c.add_argument("dir", metavar="DIR")
    c.add_argument("--router-host", action="append", default=None, metavar="NAME",
                   help="a host name or address stages dial the router by (repeatable; "
                        "localhost and 127.0.0.1 always)")
    c.add_argument("--identity", action="append", default=None, metavar="NAME",
                   help="make only these identities (repeatable; default: router, the stages, operator)")
    c.add_argument("--days", type=int, default=825, help="validity of the certificates (default 825)")
    c.set_defaults(func=cmd_certs)

    e = sub.add_parser("echo", help="print decoded messages of a key expression")
    e.add_argument("key_expr", help="e.g. atlas/atlas1/motion/command or 'atlas/**'")
    e.add_argument("--config")
    e.add_argument("--count", type=int, default=None)
    e.add_argument("--json", action="store_true", help="one JSON object a line")
    e.add_argument("--timeout", type=float, default=None, help="give up after this many seconds of silence")
    _zenoh_args(e)
    e.set_defaults(func=cmd_echo)


def main(argv: list[str] | None = None) -> int:
    """The ``atlas-cueing`` console script: the core's commands and the services'."""
    from atlas_cueing.cli import main as core_main

    return core_main(argv, extra=add_commands)
