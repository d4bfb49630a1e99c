"""Non-rigid registration of the template box onto part meshes.

The template is placed on the part (in its oriented box, bent along it, following its
cross-sections, or mapped onto a flat part's outline) and deformed onto its surface by a
coarse-to-fine Gauss-Newton non-rigid ICP, with fold-free refits where the result folds;
docs/registration.md describes every step. The modules, in the order they build on each
other:

- :mod:`.options`: :class:`RegistrationOptions` (the settings) and :class:`Registration` (the result)
- :mod:`.mesh`: the part's mesh: :func:`clean_mesh`, :func:`outward_normals`
- :mod:`.folds`: the fold test, fold-free steps and the untangle
- :mod:`.levels`: the template at each resolution of the fit
- :mod:`.start`: the start placements and the outline and sharp-edge helpers
- :mod:`.quality`: :func:`quality_report`, :func:`acap_round_trip`, :func:`count_inverted`
- :mod:`.sheets`: which pieces are open single sheets, and the two-sided target around them
- :mod:`.fit`: :func:`register` and the per-level fit
"""

from acapkit.registration.fit import register
from acapkit.registration.mesh import clean_mesh, outward_normals
from acapkit.registration.options import Registration, RegistrationOptions
from acapkit.registration.quality import acap_round_trip, count_inverted, quality_report
from acapkit.registration.start import COVERAGE, REFLEX_EDGE

#: The 0.1 name of :class:`RegistrationOptions`, kept for one version.
Options = RegistrationOptions

__all__ = [
    "COVERAGE",
    "REFLEX_EDGE",
    "Registration",
    "RegistrationOptions",
    "acap_round_trip",
    "clean_mesh",
    "count_inverted",
    "outward_normals",
    "quality_report",
    "register",
]
