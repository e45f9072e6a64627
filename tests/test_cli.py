"""The ``siloquake`` entry point: one root error, one line on failure, a light top-level help."""

from __future__ import annotations

import importlib
import inspect
import pickle
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.errors import SiloquakeError

ROOT = Path(__file__).resolve().parents[1]


def _siloquake(*args: str, code: str | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "agent.cli"]
    return subprocess.run(
        [*cmd, *args], cwd=ROOT, capture_output=True, text=True, timeout=120, check=False
    )


def _error_classes() -> list[type[BaseException]]:
    found = []
    for pkg in ("agent", "drivers", "replay"):
        for mod in pkgutil.walk_packages([str(ROOT / pkg)], prefix=f"{pkg}."):
            module = importlib.import_module(mod.name)
            for _, cls in inspect.getmembers(module, inspect.isclass):
                if issubclass(cls, BaseException) and cls.__module__ == module.__name__:
                    found.append(cls)
    return found


def test_every_error_class_derives_from_the_root():
    classes = _error_classes()
    assert len(classes) >= 20, classes  # the walk must see the modules it guards
    strays = [
        f"{c.__module__}.{c.__qualname__}" for c in classes if not issubclass(c, SiloquakeError)
    ]
    assert not strays, strays


def test_errors_built_from_fields_keep_them_and_pickle():
    from drivers.scenarios import ScenarioError, get_scenario
    from replay.keys import KeyExprError, KeyFilter

    with pytest.raises(ScenarioError) as exc:
        get_scenario("no-such-bin")
    assert exc.value.subject == "no-such-bin" and "model-400" in str(exc.value)
    with pytest.raises(KeyExprError) as kexc:
        KeyFilter(["silo//x"])
    assert kexc.value.subject == "silo//x"
    for err in (exc.value, kexc.value):  # e.g. from a worker process back to the parent
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err)


def test_an_error_inside_a_command_is_one_line_and_exit_2(tmp_path):
    # replay.keys raises KeyExprError inside `info`; only agent.cli catches it.
    r = _siloquake("info", str(tmp_path / "x.mcap"), "--keys", "silo//x")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("siloquake info: 'silo//x' is not a valid Zenoh key expression")


def test_any_siloquake_error_from_a_command_gets_exit_2_without_traceback():
    # `status` whose run() raises the root class itself, through the real entry point.
    code = (
        "import sys\n"
        "from agent import cli\n"
        "from agent.service import status_cli\n"
        "from drivers.errors import SiloquakeError\n"
        "def boom(args):\n"
        "    raise SiloquakeError('the bin is on fire')\n"
        "status_cli.run = boom\n"
        "sys.exit(cli.main(sys.argv[1:]))\n"
    )
    r = _siloquake("status", code=code)
    assert r.returncode == 2
    assert r.stderr == "siloquake status: the bin is on fire\n" and r.stdout == ""


def test_version_is_the_package_metadata():
    from importlib import metadata

    r = _siloquake("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout == f"siloquake {metadata.version('siloquake')}\n"


def test_top_level_help_imports_no_heavy_module():
    code = (
        "import sys\n"
        "from agent.cli import main\n"
        "try:\n"
        "    main(['--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "heavy = ('numpy', 'zenoh', 'numba', 'rerun', 'scipy', 'mcap')\n"
        "print('HEAVY', sorted(m for m in sys.modules if m.split('.')[0] in heavy))\n"
    )
    r = _siloquake(code=code)
    assert r.returncode == 0, r.stderr
    assert "sim " in r.stdout and "status " in r.stdout  # every subcommand is listed
    assert r.stdout.strip().splitlines()[-1] == "HEAVY []"


def test_each_subcommand_help_is_the_table_entry():
    """The one-line help of a command comes from agent.cli.SUBCOMMANDS, not its module."""
    import argparse

    from agent import cli

    for name, _, text in cli.SUBCOMMANDS:
        parser = cli.build_parser(name)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        shown = {c.dest: c.help for c in sub._choices_actions}
        assert shown[name] == text, name


def test_ctrl_c_while_a_command_loads_its_libraries_exits_130_without_traceback():
    # A real SIGINT, delivered while `agent` imports scipy (tens of seconds on a busy machine).
    code = (
        "import os, signal, sys\n"
        "class Hook:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'scipy':\n"
        "            os.kill(os.getpid(), signal.SIGINT)\n"
        "sys.meta_path.insert(0, Hook())\n"
        "from agent.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    proc = _siloquake("agent", "--help", code=code)
    assert proc.returncode == 130, proc.stderr
    assert "Traceback" not in proc.stderr


def test_library_messages_reach_users_without_colour_codes_or_rust_source_places():
    from drivers.errors import plain_text

    viewer = ("\x1b[1m\x1b[31m[ERROR winit]\x1b[0m failed to open display "
              "(crates/winit/src/platform/linux/x11/mod.rs:755:9)")  # fmt: skip
    zenoh = ("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: Address already in "
             "use (os error 98) at /root/.cargo/zenoh-link-tcp/src/unicast.rs:344.")  # fmt: skip
    assert plain_text(viewer) == "[ERROR winit] failed to open display"
    assert plain_text(zenoh).endswith("Address already in use (os error 98)")
    assert plain_text("no such alert in the journal") == "no such alert in the journal"
