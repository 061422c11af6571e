"""The one error-to-exit-code rule every command follows (DESIGN §10).

Bad input -- any :class:`Xray6dError` -- is one line on stderr and exit code 2. An error class may say otherwise
with an ``exit_code`` attribute: a device that failed is not bad input (``hardware.errors.DeviceError``: 1).
"""

from __future__ import annotations

import functools

import typer

from calibration.errors import Xray6dError


def exits_2_on_bad_input(fn):
    """Wrap a Typer command so that an :class:`Xray6dError` ends it with one line and its exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Xray6dError as exc:
            code = getattr(exc, "exit_code", 2)
            typer.echo(f"\ndevice error: {exc}" if code == 1 else f"error: {exc}", err=True)
            raise typer.Exit(code) from None

    return wrapper
