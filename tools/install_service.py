"""``intentd install-service``: the shipped systemd unit, written for the environment running it.

The unit in the package (``daemon/intentd.service``) names a placeholder interpreter; this command
writes it with ``ExecStart`` pointing at the Python of the environment intentd is installed in
(``sys.executable``: a venv's ``bin/python``, executed directly, as ``NotifyAccess=main``
needs), the configuration file given by ``--config``, and the sandbox adjusted to where that
Python lives:

* under ``/home``, ``/root`` or ``/run/user`` the unit's ``ProtectHome=yes`` would hide the
  interpreter from the service: it becomes ``ProtectHome=read-only``;
* the service runs as a dynamic user (``DynamicUser=yes``), which must be able to read the
  environment: a folder on the way that others cannot enter (``/root`` is mode 0700) is
  reported, with the fix (install the venv under ``/opt``, or set ``User=``).

``--config`` is written with the defaults (``intentd run --print-default-config``) when it does
not exist yet and ``--write-config`` is given. ``systemd-analyze verify`` checks the result when
it is installed. By default the unit goes to ``/etc/systemd/system/intentd.service``; ``--out -``
prints it instead. Then: ``systemctl daemon-reload && systemctl enable --now intentd``.

``--template`` writes the template unit ``intentd@.service`` instead (to
``/etc/systemd/system/intentd@.service``): instance ``intentd@NAME`` runs
``/etc/intentd/NAME.toml`` with daemon id NAME, so several daemons -- static shards or members of
one group behind a router -- run on one host; it is verified through an instance.
"""
from __future__ import annotations

import argparse
import os
import shutil
import stat
import subprocess
import sys
from importlib import resources
from pathlib import Path

DEFAULT_UNIT = "/etc/systemd/system/intentd.service"
DEFAULT_CONFIG = "/etc/intentd/intentd.toml"
# --template: one instance per configuration, intentd@NAME running /etc/intentd/NAME.toml
TEMPLATE_UNIT = "/etc/systemd/system/intentd@.service"
TEMPLATE_CONFIG = "/etc/intentd/%i.toml"
HOME_ROOTS = ("/home", "/root", "/run/user")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="PATH",
                        help=f"where to write the unit ('-': print it; default: {DEFAULT_UNIT}, "
                             f"with --template {TEMPLATE_UNIT})")
    parser.add_argument("--config", metavar="PATH",
                        help=f"the configuration the service runs with (default: {DEFAULT_CONFIG}, with --template "
                             f"{TEMPLATE_CONFIG.replace('%', '%%')}: %%i is the instance name)")
    parser.add_argument("--template", action="store_true",
                        help="write the template unit intentd@.service: one instance per configuration, "
                             "the instance name its daemon id (several daemons on one host)")
    parser.add_argument("--write-config", action="store_true",
                        help="also write --config with the defaults when it does not exist")
    parser.add_argument("--python", default=sys.executable, metavar="PATH",
                        help="the interpreter of the environment intentd is installed in (default: this one, %(default)s)")
    parser.add_argument("--no-verify", action="store_true", help="skip systemd-analyze verify")


def shipped_unit(template: bool = False) -> str:
    return (resources.files("intentd.daemon") / ("intentd@.service" if template else "intentd.service")).read_text()


def unreadable_by_others(path: Path) -> Path | None:
    """The first folder on the way to ``path`` that other users cannot traverse, or None."""
    for parent in reversed(path.parents):
        try:
            mode = parent.stat().st_mode
        except OSError:
            return parent
        if not mode & stat.S_IXOTH:
            return parent
    return None


def render_unit(template: str, python: str, config: str) -> tuple[str, list[str]]:
    """The unit text for ``python`` and ``config``, and notes on what was adjusted and why."""
    notes = []
    lines = []
    for line in template.splitlines():
        if line.startswith("ExecStart="):
            # the template's own arguments after the configuration (the template's --daemon-id %i) stay
            after = line.split(" --config ", 1)[1].split(" ", 1)[1:] if " --config " in line else []
            line = " ".join([f"ExecStart={python} -m intentd.tools.cli run --config {config}", *after])
        elif line.startswith("ReadOnlyPaths=") and not config.startswith("/etc/intentd/"):
            line = f"ReadOnlyPaths=-/etc/intentd -{Path(config).parent}"
        elif line == "ProtectHome=yes" and python.startswith(HOME_ROOTS):
            line = "ProtectHome=read-only"
            notes.append(f"{python} is under a home folder: ProtectHome=read-only instead of yes, "
                         "so the service can run it")
        lines.append(line)
    header = ["# Written by `intentd install-service` for this environment."]
    return "\n".join(header + lines) + "\n", notes


def run(args: argparse.Namespace) -> int:
    args.out = args.out or (TEMPLATE_UNIT if args.template else DEFAULT_UNIT)
    args.config = args.config or (TEMPLATE_CONFIG if args.template else DEFAULT_CONFIG)
    python = os.path.abspath(args.python)
    if not (os.path.isfile(python) and os.access(python, os.X_OK)):
        print(f"intentd install-service: {python} is not an executable interpreter", file=sys.stderr)
        return 2
    if not os.path.isabs(args.config):
        print(f"intentd install-service: --config must be an absolute path, got {args.config!r}", file=sys.stderr)
        return 2
    text, notes = render_unit(shipped_unit(args.template), python, args.config)
    blocked = unreadable_by_others(Path(python))
    if blocked is not None:
        notes.append(f"warning: {blocked} is not enterable by other users, so the service's dynamic user cannot "
                     f"run {python}: install the environment under /opt (python3 -m venv /opt/intentd), "
                     "or add User= with an account that can read it")
    if "%i" in args.config:
        notes.append(f"each instance NAME runs {args.config.replace('%i', 'NAME')} as daemon id NAME: "
                     "`intentd run --print-default-config > " + args.config.replace("%i", "NAME") + "`")
    elif args.write_config and not os.path.exists(args.config):
        from intentd.daemon.config import default_config_text

        Path(args.config).parent.mkdir(parents=True, exist_ok=True)
        Path(args.config).write_text(default_config_text())
        notes.append(f"wrote the default configuration to {args.config}")
    elif not os.path.exists(args.config):
        notes.append(f"{args.config} does not exist yet: `intentd run --print-default-config > {args.config}` "
                     "(or --write-config)")
    if args.out == "-":
        sys.stdout.write(text)
        unit_path = None
    else:
        unit_path = Path(args.out)
        try:
            unit_path.parent.mkdir(parents=True, exist_ok=True)
            partial = unit_path.with_name(unit_path.name + ".partial")
            partial.write_text(text)
            os.replace(partial, unit_path)
        except OSError as error:
            print(f"intentd install-service: cannot write {unit_path}: {error.strerror or error} "
                  "(run as root, or --out PATH)", file=sys.stderr)
            return 1
        print(f"intentd install-service: wrote {unit_path} (ExecStart {python})", file=sys.stderr)
    for note in notes:
        print(f"intentd install-service: {note}", file=sys.stderr)
    if unit_path is not None and not args.no_verify and shutil.which("systemd-analyze"):
        # a template is verified through an instance of it (systemd loads the template for it)
        verified = unit_path.with_name(unit_path.name.replace("@.", "@verify.")) if args.template else unit_path
        result = subprocess.run(["systemd-analyze", "verify", str(verified)], capture_output=True, text=True,
                                timeout=60)
        output = (result.stdout + result.stderr).strip()
        if result.returncode != 0:
            print(f"intentd install-service: systemd-analyze verify failed:\n{output}", file=sys.stderr)
            return 1
        print("intentd install-service: systemd-analyze verify passed", file=sys.stderr)
    if unit_path is not None:
        print("intentd install-service: next: systemctl daemon-reload && systemctl enable --now "
              f"{unit_path.stem + 'NAME' if args.template else unit_path.stem}", file=sys.stderr)
    return 0
