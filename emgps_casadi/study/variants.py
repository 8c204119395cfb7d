"""The rows of the reproduction study (SPEC §10): the paper's six variants and the rows that measure our departures."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import UsageError


@dataclass(frozen=True)
class Variant:
    """One row of the study: a baseline run, or EM-GPS from a baseline row of the same seed."""

    name: str
    algorithm: str
    """``gps-pi | gps-ilqg | gps-md`` (a baseline) or ``emgps-pi | emgps-ilqg | emgps-md``."""
    identification: str = "gps"
    """The baseline's dynamics fit (``"gps"``: GPS's regression on the measured states)."""
    start_from: str | None = None
    """EM-GPS: the name of the baseline row whose final local controllers it starts from."""
    step_rule: str | None = None
    """EM-GPS: EM's step rule (``None``: :attr:`EMSettings.step_rule`'s default; ``"paper"``: the paper's
    iteration, :meth:`EMSettings.paper`)."""
    step_input: bool = False
    """EM-GPS: the global policy also sees ``k / K``."""
    penalises_tested_action: bool = False
    """EM-GPS: EM penalises the tested action's spread (:attr:`~emgps_casadi.em.EMSettings.tested_action_weight`),
    with the study's :attr:`~emgps_casadi.study.StudyConfig.tested_action_weight` (a weight is on its task's cost scale)."""
    measures: str = ""
    """What the row is there to show (one line for the report; ``{field}`` names a study setting, see :meth:`describe`)."""

    def describe(self, config) -> str:
        """Return :attr:`measures` with the study settings it names filled in from ``config``."""
        return self.measures.format(**config.to_dict())

    @property
    def is_emgps(self) -> bool:
        return self.start_from is not None

    @property
    def folder(self) -> str:
        return self.name.replace("/", "_").replace(":", "-")


VARIANTS: tuple[Variant, ...] = (
    Variant("GPS:PI", "gps-pi", measures="the paper's baseline PI²-GPS"),
    Variant("GPS:iLQG", "gps-ilqg", measures="the paper's baseline PILQR-GPS (GPS-style fit)"),
    Variant("GPS:MD", "gps-md", measures="the paper's baseline mirror-descent GPS (GPS-style fit)"),
    Variant("EM-GPS:PI", "emgps-pi", start_from="GPS:PI", measures="EM-GPS from GPS:PI"),
    Variant("EM-GPS:iLQG", "emgps-ilqg", start_from="GPS:iLQG", measures="EM-GPS from GPS:iLQG"),
    Variant("EM-GPS:MD", "emgps-md", start_from="GPS:MD", measures="EM-GPS from GPS:MD"),
    # departures from the paper, each beside the row it changes
    Variant("GPS:MD/noise-aware fit", "gps-md", identification="noise-aware",
            measures="what the identification alone adds: GPS:MD with EM's noise-aware fit"),
    Variant("EM-GPS:MD/paper step", "emgps-md", start_from="GPS:MD", step_rule="paper",
            measures="what the step rule adds: EM-GPS:MD with the paper's literal EM iteration"),
    Variant("EM-GPS:MD/step input", "emgps-md", start_from="GPS:MD", step_input=True,
            measures="what a time-varying policy keeps: EM-GPS:MD whose network also sees k/K"),
    Variant("EM-GPS:MD/tested action", "emgps-md", start_from="GPS:MD", penalises_tested_action=True,
            measures="what success costs when asked for: EM-GPS:MD whose EM penalises the tested action "
                     "(w = {tested_action_weight:g})"),
    Variant("EM-GPS:MD/step input+tested action", "emgps-md", start_from="GPS:MD", step_input=True,
            penalises_tested_action=True,
            measures="whether a time-varying policy keeps the success EM is asked for: both departures above"),
    Variant("EM-GPS:PI/step input+tested action", "emgps-pi", start_from="GPS:PI", step_input=True,
            penalises_tested_action=True, measures="the same two departures from GPS:PI"),
    Variant("EM-GPS:iLQG/step input+tested action", "emgps-ilqg", start_from="GPS:iLQG", step_input=True,
            penalises_tested_action=True, measures="the same two departures from GPS:iLQG"),
)
"""Every row, baselines first (EM-GPS rows need their baseline's controllers)."""

PAPER_VARIANTS = ("GPS:PI", "GPS:iLQG", "GPS:MD", "EM-GPS:PI", "EM-GPS:iLQG", "EM-GPS:MD")


def variant(name: str) -> Variant:
    """Return the row called ``name`` (unknown names raise ``ValueError`` listing the known ones)."""
    for v in VARIANTS:
        if v.name == name:
            return v
    raise UsageError(f"unknown study variant {name!r} (known: {', '.join(v.name for v in VARIANTS)})")
