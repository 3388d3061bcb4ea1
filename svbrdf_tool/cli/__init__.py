"""The ``svbrdf-tool`` command line: parses arguments and calls the library, nothing more.

Each command lives in its own module of this package (listed in
``COMMAND_MODULES``) and defines a click command named ``command``.  Errors a
user can cause (:class:`~svbrdf_tool.errors.SvbrdfError`) become one line on
stderr and exit status 2; Ctrl-C exits with 130.  Set ``SVBRDF_TOOL_DEBUG=1``
for tracebacks of unexpected errors.
"""

from __future__ import annotations

import importlib
import os
import sys

import click

from .._version import __version__
from ..errors import SvbrdfError

COMMAND_MODULES = [
    "info",
    "simulate", "relight", "validate",
    "reconstruct",
    "batch",
    "compare",
    "train", "evaluate",
    "export_gltf",
    "export_usd",
    "export_onnx",
    "view",
]


class _Group(click.Group):
    def list_commands(self, ctx):
        self._load()
        return sorted(self.commands)

    def get_command(self, ctx, name):
        self._load()
        return self.commands.get(name)

    def _load(self):
        if getattr(self, "_loaded", False):
            return
        self._loaded = True
        for mod in COMMAND_MODULES:
            cmd = importlib.import_module(f"{__name__}.{mod}").command
            self.add_command(cmd)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="svbrdf-tool")
def cli():
    """svbrdf-tool: neural reflectance capture on a near-field lightstage.

    Typical use: `svbrdf-tool reconstruct --patterns P.npy SCAN_DIR -o OUT`.
    """


def main(argv=None):
    """Console entry point."""
    try:
        cli.main(args=argv, prog_name="svbrdf-tool", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("interrupted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except SvbrdfError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    except MemoryError:
        click.echo("error: out of memory (try a lower --resolution or a smaller --chunk)", err=True)
        sys.exit(2)
    except Exception as e:  # an internal bug: one line unless debugging
        if os.environ.get("SVBRDF_TOOL_DEBUG"):
            raise
        click.echo(f"internal error: {type(e).__name__}: {e} (set SVBRDF_TOOL_DEBUG=1 for a traceback)", err=True)
        sys.exit(1)
    sys.exit(0)
