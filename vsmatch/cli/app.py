"""The ``vsmatch`` command line: one click group, one function per command.

Every expected failure is a :class:`VsmatchError`; :class:`VsmatchGroup` is the single place
that turns it into ``error: <message>`` on stderr and the error's exit code. Commands live in one module per
group (``pose``: pair, batch, reconstruct; ``evaluation``: eval; ``export``: export-onnx;
``training``: train, dataset), each a function named for its command, decorated with
``@main.command()``.
"""
from __future__ import annotations

import click

from vsmatch import __version__
from vsmatch.errors import Interrupted, as_known, one_line


class VsmatchGroup(click.Group):
    """click group that reports VsmatchError as one line and exits with its code.

    Ctrl-C (KeyboardInterrupt) is one line too, with the conventional exit code 130 (128 +
    SIGINT) instead of click's bare "Aborted!" and 1; batch says how to resume.
    """

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            click.echo("error: interrupted", err=True)
            ctx.exit(Interrupted.exit_code)
        except Exception as exc:  # noqa: BLE001 - errors.as_known decides what is expected
            known = as_known(exc)
            if known is None:
                raise  # a bug: keep the traceback
            click.echo(f"error: {one_line(known)}", err=True)
            ctx.exit(known.exit_code)


@click.group(cls=VsmatchGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(version=__version__, prog_name="vsmatch", message="%(prog)s %(version)s")
def main() -> None:
    """vsmatch: relative pose (R, t) of two photos: SIFT -> VSFormer -> E -> R, t.

    The intrinsics K come from a file (--K), else EXIF, else the focal length is estimated from
    the pair. Exit codes: 0 ok, 2 bad option or input file, 3 no pose, 4 some batch pairs
    failed, 130 interrupted (Ctrl-C), 1 other expected failures.
    """
