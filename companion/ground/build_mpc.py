"""``./scripts/build-mpc``: compile the follower MPC's functions once, at install time.

The compiled code is cached on disk keyed by the problem's structure (``companion.onboard.codecache``), so
no flight pays a compile; this command fills the cache for the default settings and every scenario's.
"""
from __future__ import annotations

import os
import sys
from typing import Sequence

from companion.onboard.codecache import MODE_ENV, build_for


def main(argv: Sequence[str]) -> int:
    """``python -m companion.ground.build_mpc [SCENARIO ...]`` (``./scripts/build-mpc``): compile the default settings (N = 10, 5, 3)
    and the follower settings of the given scenarios (default: every scenario in ``config/scenarios/``)."""
    os.environ.pop(MODE_ENV, None)
    from companion import scenario as scenario_mod
    from companion.core.follower import FollowerSettings

    names = [f"default N = {n}" for n in (10, 5, 3)]
    settings = [FollowerSettings(n_elements=n) for n in (10, 5, 3)]
    for sc_name in (argv or scenario_mod.available()):
        sc = scenario_mod.load(sc_name)
        if sc.followers:
            names.append(f"scenario {sc.name}")
            settings.append(sc.follower_settings())
    res = build_for(settings, names)
    return 0 if all(ok for _, ok, _ in res) else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
