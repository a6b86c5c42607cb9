"""Errors and warnings for bad input data.

Every message names the offending file (and the split-file line where there is one) and says how to
fix it, because the usual cause is a data set on disk that does not match the expected layout.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

__all__ = ["DataError", "DataWarning", "raise_or_warn_problems"]


class DataError(ValueError):
    """Input data is missing, unreadable or inconsistent. The message names the file and the fix."""


class DataWarning(UserWarning):
    """Emitted when bad samples are skipped because ``skip_bad=True`` was requested."""


_SHOWN = 5


def raise_or_warn_problems(problems: Sequence[str], *, total: int, what: str, skip_bad: bool, fix: str) -> None:
    """Raise a :class:`DataError` listing ``problems``, or warn with their count when ``skip_bad``.

    Args:
        problems: one message per bad sample (each names its file and line).
        total: how many samples were checked, for the count in the message.
        what: the data set being built, e.g. ``"SCARED train split /data/splits/train_files.txt"``.
        skip_bad: when True the bad samples are dropped by the caller and only a warning is emitted.
        fix: the advice appended to the error.
    """
    if not problems:
        return
    shown = "\n  ".join(problems[:_SHOWN])
    more = f"\n  ... and {len(problems) - _SHOWN} more" if len(problems) > _SHOWN else ""
    if skip_bad:
        warnings.warn(
            f"{what}: skipped {len(problems)} of {total} samples with bad input "
            f"(skip_bad=True). First ones:\n  {shown}{more}",
            DataWarning,
            stacklevel=3,
        )
        return
    raise DataError(
        f"{what}: {len(problems)} of {total} samples have bad input:\n  {shown}{more}\n"
        f"{fix} Or pass skip_bad=True to drop such samples with a warning."
    )
