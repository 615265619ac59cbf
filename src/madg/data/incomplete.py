"""Episodes with missing values in imported arrays (``madg import --incomplete``).

madg's data sets hold complete episodes of one length. Recorded data often has gaps or
episodes of different lengths, stored padded with NaN; an import finds every episode
with a NaN or infinite state (or control) and either stops with one line that says how
many there are and where the first gap is (``"error"``, the default), or leaves those
episodes out (``"drop"``) and says how many it dropped.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from madg.errors import DataError, InvalidValueError

INCOMPLETE = ("error", "drop")
"""What an import does with episodes that have missing values."""


def check_incomplete(incomplete: str) -> None:
    """InvalidValueError for an ``incomplete`` not in :data:`INCOMPLETE`."""
    if incomplete not in INCOMPLETE:
        raise InvalidValueError(f"unknown incomplete {incomplete!r}; choose from "
                                f"{', '.join(INCOMPLETE)}")


def complete_episodes(path: Path, name: str, x: Tensor, controls: Tensor | None,
                      incomplete: str) -> Tensor | None:
    """The mask (E,) of the episodes whose ``x`` (E, T+1, N, n) and ``controls``
    (E, T, N, m) are all finite, or None where every episode is. ``incomplete="error"``
    raises DataError naming the first gap; ``"drop"`` raises only where no episode is
    complete."""
    check_incomplete(incomplete)
    bad_x = ~torch.isfinite(x).flatten(3).all(-1)  # (E, T+1, N)
    bad_u = (torch.zeros_like(bad_x[:, 1:]) if controls is None
             else ~torch.isfinite(controls).flatten(3).all(-1))
    bad = bad_x.flatten(1).any(1) | bad_u.flatten(1).any(1)
    if not bool(bad.any()):
        return None
    E, n_bad = int(bad.numel()), int(bad.sum())
    if incomplete == "drop" and n_bad < E:
        return ~bad
    e = int(torch.nonzero(bad)[0])
    where = ("controls", bad_u[e]) if not bool(bad_x[e].any()) else (repr(name), bad_x[e])
    t, agent = (int(v) for v in torch.nonzero(where[1])[0])
    first = f"the first in episode {e}, {where[0]} of agent {agent} from step {t}"
    if incomplete == "drop":
        raise DataError(f"{path}: every one of the {E} episodes has missing (NaN or inf) "
                        f"values ({first}); none is left to import")
    raise DataError(f"{path}: {n_bad} of {E} episodes have missing (NaN or inf) values "
                    f"({first}); madg needs complete episodes of one length: pass "
                    "--incomplete drop to leave them out, or trim the episodes")
