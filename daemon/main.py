"""``intentd run``: the prediction daemon over Zenoh.

    intentd run --config /etc/intentd/intentd.toml
    intentd run --print-default-config > intentd.toml

Configuration: the TOML file (every key documented in the default file), then flags, which win.
The Zenoh session comes from ``[zenoh]`` or a Zenoh JSON5 file (``--zenoh-config`` or the
``ZENOH_CONFIG`` environment variable). Exit codes: 0 after a clean stop (SIGTERM, SIGINT),
2 for an invalid configuration or model (the message names the key or the file) and when another
daemon with the same ``daemon.id`` and ``daemon.prefix`` is alive, 1 when the Zenoh session cannot
be opened in peer mode. In client mode a router that is not up yet is waited for (backoff up to
1 s, ``STATUS=`` says so), and ``READY=1`` follows once connected.

Signals: SIGTERM and SIGINT stop the loop at once (the session is closed on the way out); SIGHUP
reloads the configuration file and the model -- built on a thread of its own, adopted by the loop
-- keeping the running ones if the new ones are invalid or cannot be loaded at all. Keys that shape the session (``daemon.prefix``, ``daemon.id``, ``daemon.queue_capacity``, ``daemon.subjects``, ``daemon.group``,
``[zenoh]``) need a restart and are kept at their running values on reload.

Under systemd (``Type=notify``): ``READY=1`` once subscribed, ``WATCHDOG=1`` from the loop at half
``WATCHDOG_USEC``, ``STATUS=`` lines, ``RELOADING=1`` around a reload, ``STOPPING=1`` on the way out.
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import logging
import signal
import sys
import threading
import time
from pathlib import Path

from intentd.daemon.config import Config, ConfigError, apply_overrides, default_config_text, endpoints_text, load_config

log = logging.getLogger("intentd.daemon")
#: The per-sample budget (ms) under which a pooled model is warned about at load.
POOLED_BUDGET_MS = 10.0

# flag attribute -> dotted configuration key
FLAG_KEYS = {
    "prefix": "daemon.prefix",
    "model": "daemon.model",
    "daemon_id": "daemon.id",
    "budget_ms": "daemon.budget_ms",
    "publish_every_tick": "daemon.publish_every_tick",
    "status_period_s": "daemon.status_period_s",
    "receive": "daemon.receive",
    "log_level": "daemon.log_level",
    "mode": "zenoh.mode",
    "listen": "zenoh.listen",
    "connect": "zenoh.connect",
    "zenoh_config": "zenoh.config_file",
    "intent_switch_hazard": "posterior.intent_switch_hazard",
    "forecast_covariance": "posterior.forecast_covariance",
    "forecast_dtype": "posterior.forecast_dtype",
    "subjects": "daemon.subjects",
    "group": "daemon.group",
}
RESTART_ONLY = ("prefix", "id", "queue_capacity", "receive", "subjects", "group")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="PATH", help="TOML configuration file (default: the built-in defaults)")
    parser.add_argument("--print-default-config", action="store_true",
                        help="print the documented default configuration and exit")
    parser.add_argument("--check-config", action="store_true",
                        help="validate the configuration and the model, then exit (0 valid, 2 invalid)")
    parser.add_argument("--prefix", help="key prefix of every topic (daemon.prefix)")
    parser.add_argument("--model", metavar="PATH", help="model file (daemon.model; default: the packaged model)")
    parser.add_argument("--daemon-id", help="this daemon's id in its status, errors and liveliness keys")
    parser.add_argument("--budget-ms", type=float, help="per-sample latency budget in ms (daemon.budget_ms)")
    parser.add_argument("--publish-every-tick", action="store_const", const=True, default=None,
                        help="also publish every subject's prediction at every tick")
    parser.add_argument("--status-period-s", type=float, help="status put period in seconds")
    parser.add_argument("--receive", choices=("direct", "queue"),
                        help="hand every input to the loop thread (queue, the default) or handle it on the "
                             "Zenoh thread when the daemon is free (direct; daemon.receive)")
    parser.add_argument("--intent-switch-hazard", type=float, metavar="H",
                        help="per-step goal-switch probability (0 = off)")
    parser.add_argument("--forecast-covariance", action="store_const", const=True, default=None,
                        help="serve each forecast's covariance (calibrated when the model carries a spread "
                             "calibration; posterior.forecast_covariance)")
    parser.add_argument("--forecast-dtype", choices=("f8", "f4"),
                        help="the forecast arrays' wire dtype: f8, or f4 for half the bytes (posterior.forecast_dtype)")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    parser.add_argument("--subjects", metavar="CHUNK",
                        help="the subjects served, one key-expression chunk such as 'cell-a-$*' (daemon.subjects)")
    parser.add_argument("--group", metavar="NAME",
                        help="share the subjects with the other daemons of this group (daemon.group)")
    parser.add_argument("--mode", choices=("peer", "client"), help="Zenoh session mode")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the file's)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="Zenoh connect endpoint, e.g. a router's tcp/10.0.0.2:7447 (repeatable)")
    parser.add_argument("--zenoh-config", metavar="PATH",
                        help="Zenoh JSON5 configuration used instead of [zenoh] (also: ZENOH_CONFIG)")


def build_config(args: argparse.Namespace) -> Config:
    try:
        cfg = load_config(args.config)
    except (RecursionError, MemoryError, OverflowError, ArithmeticError, LookupError, TypeError) as exc:
        raise ConfigError("", f"configuration {args.config} cannot be loaded ({type(exc).__name__})") from None
    return apply_overrides(cfg, {key: getattr(args, attr, None) for attr, key in FLAG_KEYS.items()})


def load_daemon_model(cfg: Config):
    """The model named by ``daemon.model`` (or the packaged one); raises ValueError with the file."""
    from intentd.daemon.limits import check_model_sizes
    from intentd.daemon.model.loader import default_model_path, load_model
    from intentd.daemon.model.served import served_model

    path = Path(cfg.daemon.model) if cfg.daemon.model else default_model_path()
    try:
        model = served_model(load_model(path))
        check_model_sizes(model)
        model.warm_up(cfg.posterior.forecast_steps)  # off the loop: the first reach costs what the next do
    except (OSError, ValueError) as exc:  # ModelFileError is a ValueError
        raise ValueError(f"model {path}: {exc}") from None
    except (RecursionError, MemoryError, OverflowError, ArithmeticError, LookupError, TypeError) as exc:
        # nothing a file holds may stop the daemon: JSON nested thousands deep, sizes no memory
        # holds -- the model is refused like any invalid one
        raise ValueError(f"model {path}: cannot be loaded ({type(exc).__name__}: {str(exc)[:200]})") from None
    if model.kind == "pooled" and cfg.daemon.budget_ms < POOLED_BUDGET_MS:
        # measured (README, "Served"): under 2 ms most of a pooled model's forecasts are skipped
        log.warning("model %s is pooled with the reach shape: its kept samples cost milliseconds, and under "
                    "daemon.budget_ms = %g most forecasts will be skipped (--budget-ms %g keeps them)",
                    path, cfg.daemon.budget_ms, POOLED_BUDGET_MS)
    return model, str(path)


def _keep_session_settings(new: Config, running: Config) -> Config:
    """Reload cannot move the session: keep its keys, warn about changes."""
    kept = {k: getattr(running.daemon, k) for k in RESTART_ONLY}
    changed = [f"daemon.{k}" for k in RESTART_ONLY if getattr(new.daemon, k) != kept[k]]
    if new.zenoh != running.zenoh:
        changed.append("zenoh")
    if changed:
        log.warning("reload: %s change(s) need a restart; running values kept", ", ".join(changed))
    return dataclasses.replace(new, daemon=dataclasses.replace(new.daemon, **kept), zenoh=running.zenoh)


RELEASE_RECHECK_S = 1.0  # a released subject's state is dropped again this long after the release
RETRY_FIRST_S = 0.1  # client mode: first wait for the router, doubled up to RETRY_MAX_S
RETRY_MAX_S = 1.0


def _open_with_retry(io, cfg: Config, loop, notifier, watchdog, sleep=time.sleep) -> bool:
    """Open the session. In client mode a router that is not up yet is waited for, with backoff
    (``RETRY_FIRST_S`` doubling to ``RETRY_MAX_S``), reported in ``STATUS=``, the watchdog fed
    meanwhile; READY follows once connected. False when a stop was requested while waiting."""
    import zenoh

    wait, attempt = RETRY_FIRST_S, 0
    while True:
        try:
            io.open()
            if attempt:
                log.info("connected to the router after %d attempts", attempt + 1)
            return True
        except zenoh.ZError as exc:
            if cfg.zenoh.mode != "client":
                raise
            attempt += 1
            log.warning("router not reachable (%s); retrying in %.1f s", exc, wait)
            notifier.status(f"waiting for the router (attempt {attempt}): {str(exc)[:120]}")
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            if loop.stop_requested:
                return False
            watchdog.tick()
            sleep(0.05)
        wait = min(2 * wait, RETRY_MAX_S)


def run(args: argparse.Namespace) -> int:
    if args.print_default_config:
        sys.stdout.write(default_config_text())
        return 0
    from intentd.daemon.systemd import Notifier, Watchdog, configure_logging, watchdog_period

    configure_logging(args.log_level or "info")
    try:
        cfg = build_config(args)
    except ConfigError as exc:
        log.error("invalid configuration: %s", exc)
        return 2
    configure_logging(cfg.daemon.log_level)
    try:
        model, model_path = load_daemon_model(cfg)
    except ValueError as exc:
        log.error("invalid model: %s", exc)
        return 2
    if args.check_config:
        log.info("configuration and model are valid")
        return 0

    import zenoh

    from intentd.daemon.inbox import Inbox
    from intentd.daemon.loop import Loop
    from intentd.daemon.runtime import Dispatcher, Runtime
    from intentd.daemon.zenoh_io import DuplicateDaemon, ZenohIO

    # the Zenoh receive thread needs the GIL to handle or queue a sample: hand it over sooner
    # than 5 ms
    sys.setswitchinterval(0.0005)
    notifier = Notifier()
    watchdog = Watchdog(notifier, watchdog_period())
    inbox = Inbox(cfg.daemon.queue_capacity)
    io = ZenohIO(cfg, None)
    runtime = Runtime(cfg, model, io, model_path=model_path)
    dispatcher = Dispatcher(runtime, inbox, direct=cfg.daemon.receive == "direct")
    io.inbox = dispatcher
    loop = Loop(runtime, inbox, watchdog, notifier, dispatcher=dispatcher)

    def release(subject: str) -> None:
        """A subject this daemon's group moved away: its state goes, in the loop thread that owns
        it -- now, and once more after RELEASE_RECHECK_S, because a sample queued before its
        subscription went may have brought it back meanwhile (unless it has moved back here)."""
        def drop() -> None:
            if not io.serves(subject):
                runtime.drop_subject(subject)

        loop.call_soon(drop)
        timer = threading.Timer(RELEASE_RECHECK_S, loop.call_soon, (drop,))
        timer.daemon = True
        timer.start()

    io.on_release = release

    reloading = threading.Lock()  # one reload at a time; a SIGHUP during one is ignored (logged)

    def load_new() -> None:
        """Off the loop thread: read and build the new configuration and model (a large model must
        not stall serving, the watchdog or signals), then hand them to the loop to adopt."""
        try:
            new_cfg = _keep_session_settings(build_config(args), runtime.cfg)
            new_model, new_path = load_daemon_model(new_cfg)
        except (ConfigError, ValueError) as exc:
            loop.call_soon(lambda exc=exc: refused(exc))
            return
        except Exception as exc:  # noqa: BLE001 -- nothing a file holds may stop the daemon
            log.exception("reload")
            loop.call_soon(lambda exc=exc: refused(exc))
            return

        def adopt() -> None:
            try:
                configure_logging(new_cfg.daemon.log_level)
                runtime.reconfigure(new_cfg, new_model, new_path)
            finally:
                reloading.release()
            log.info("reloaded configuration %s and model %s", new_cfg.source or "(defaults)", new_path)
            notifier.ready(f"reloaded; model {new_path}")

        loop.call_soon(adopt)

    def refused(exc: Exception) -> None:
        reloading.release()
        runtime.refused_reloads += 1
        log.error("reload refused, running configuration and model kept: %s", exc)
        notifier.ready(f"reload refused: {str(exc)[:200]}")

    def reload() -> None:
        if not reloading.acquire(blocking=False):
            log.warning("reload requested while one is in progress: ignored")
            return
        notifier.reloading()
        threading.Thread(target=load_new, name="intentd-reload", daemon=True).start()

    loop.on_reload = reload
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    signal.signal(signal.SIGTERM, lambda *_: loop.request_stop())
    signal.signal(signal.SIGINT, lambda *_: loop.request_stop())
    signal.signal(signal.SIGHUP, lambda *_: loop.request_reload())
    try:
        try:
            if not _open_with_retry(io, cfg, loop, notifier, watchdog):
                return 0  # stopped while waiting for the router
        except zenoh.ZError as exc:
            log.error("cannot open the Zenoh session: %s", exc)
            return 1
        except DuplicateDaemon as exc:
            log.error("refusing to start: %s", exc)
            notifier.stopping(f"refused: {exc}")
            return 2
        runtime.publish_status()
        # what exists now lives as long as the process: keep it out of the collector's way, so
        # collections during serving stay short
        gc.collect()
        gc.freeze()
        notifier.ready(f"serving {cfg.daemon.prefix}/{cfg.daemon.subjects}/hand{' in group ' + cfg.daemon.group if cfg.daemon.group else ''} with model {model_path}")
        log.info("ready: prefix %s, daemon %s, %s, model %s (dt %.4g s), budget %.3g ms%s",
                 cfg.daemon.prefix, cfg.daemon.id, endpoints_text(cfg.zenoh), model_path, model.forecast_step_s, cfg.daemon.budget_ms,
                 f", watchdog every {watchdog.interval_s:.3g} s" if watchdog.enabled else "")
        loop.run()
        log.info("stopping")
    finally:
        notifier.stopping()
        io.close()
        notifier.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
