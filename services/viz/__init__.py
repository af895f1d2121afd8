"""Rerun recordings of the product's data: the entity-path scheme (:mod:`stagehil.viz.paths`), pure
conversions (:mod:`~stagehil.viz.archetypes`), the blueprint, the live recorder and the report.

Importing this package switches rerun's usage analytics off for this process and every process it
starts: ``re_analytics`` disables itself when ``CI`` is set (its ``FORCE_RERUN_ANALYTICS`` override
is removed), and rerun's OpenTelemetry tracing stays off (``TELEMETRY_ENABLED=false``). The SDK
in-process only writes the files it is asked to; nothing is written to the home directory.
"""

from __future__ import annotations

import os


def analytics_off(env: dict[str, str] | os._Environ) -> dict[str, str] | os._Environ:
    """``env`` with rerun's analytics and telemetry switched off (modified in place, returned)."""
    env.pop("FORCE_RERUN_ANALYTICS", None)
    env["CI"] = env.get("CI") or "1"
    env["TELEMETRY_ENABLED"] = "false"
    return env


analytics_off(os.environ)
