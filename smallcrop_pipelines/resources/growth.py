"""Settings of the growth model that a season cannot give itself: the growth noise of a source.

``growth_summary`` corrects the abscise percent for the growth noise that the season's own tracks
imply (:mod:`~smallcrop_pipelines.growth.noise`), which needs fruit measured on three days or
more. A season of two capture days — the caliper routine's two measurements per spray — has no
such estimate, and its ``abscise_percent_corrected`` is then NULL. :class:`GrowthSettings` gives,
per source, a growth noise to use there instead: one measured on an earlier season of the same
rig and protocol (that season's ``growth_summary.growth_noise_mm``), which the pipeline never
makes up itself. The season's own estimate, where it has one, is always used first;
``growth_summary.growth_noise_from`` says which was used (``season`` or ``configured``).

In a resource preset (``resources/<env>.yaml``)::

    growth:
      kind: greene
      config:
        growth_noise_mm: {vision: 0.18}

The preset is the one place for it, so the fruitlet, caliper and report jobs, the UI and the daily
schedule all compute the same summary.
"""

from __future__ import annotations

import math
import numbers

import dagster as dg
from pydantic import Field

from smallcrop_pipelines.growth import SOURCES

#: Largest growth noise accepted (mm): a growth's noise std is a few tenths of a millimetre for
#: vision and calipers alike; several millimetres is a unit mistake (µm, or a diameter).
MAX_GROWTH_NOISE_MM = 2.0


class GrowthSettings(dg.ConfigurableResource):
    """The growth model's settings (module docstring)."""

    growth_noise_mm: dict[str, float] = Field(
        default_factory=dict,
        description=(
            "Per source (vision, caliper), the std of a growth's noise in mm, used for "
            "abscise_percent_corrected where the season's own tracks give no estimate (two capture days)."
        ),
    )

    def fallback_noise(self) -> dict[str, float]:
        """The configured noise per source, checked.

        Raises:
            ValueError: an unknown source, or a noise that is not a finite number in
                ``[0, MAX_GROWTH_NOISE_MM]``, naming the setting.
        """
        out: dict[str, float] = {}
        for source, value in self.growth_noise_mm.items():
            field = f"growth.config.growth_noise_mm.{source}"
            if source not in SOURCES:
                raise ValueError(f"{field}: unknown source {source!r} (one of {', '.join(SOURCES)})")
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValueError(f"{field}: must be a finite number of mm (got {value!r})")
            if not 0.0 <= float(value) <= MAX_GROWTH_NOISE_MM:
                raise ValueError(
                    f"{field}: {value!r} mm is not a growth noise (0 to {MAX_GROWTH_NOISE_MM} mm; "
                    "a season's own estimate is growth_summary.growth_noise_mm)"
                )
            out[source] = float(value)
        return out


#: Preset kinds of the ``growth`` resource (one: Greene's model).
GROWTH_BACKENDS = {"greene": GrowthSettings}
