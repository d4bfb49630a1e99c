"""What a registration is asked for and what it gives back: its settings and its result."""

from dataclasses import dataclass, field

import numpy as np

from acapkit.geometry import boxes as obb


@dataclass(frozen=True)
class RegistrationOptions:
    """Registration settings (defaults tuned on the procedural benchmark parts).

    Attributes
    ----------
    levels : tuple of (segments, iterations, rigidity_start, rigidity_end)
      Coarse to fine: the template subdivided ``segments`` times per cube edge (30 is
      the template itself, and must come last), the Gauss-Newton iterations on it and
      its regulariser weight schedule (geometric). Each level starts from the previous one's
      result, interpolated.
    samples : int              target surface samples (point-to-plane targets)
    reverse_samples : int      of those, how many pull the template's closest point
    reverse_weight : float     weight of that pull (fades out over each level)
    min_facing : float         cosine below which a vertex ignores a sample facing away
    local_model : str          "affine" (the one-ring's deformation gradient) or "rigid"
                               (its rotation, ARAP): what the regulariser keeps
    bent_start : float         start from the box bent along the part's centre curve when
                               that start's distance to the part is below this fraction of
                               the straight box's and it covers the part (:data:`COVERAGE`);
                               where it is closer but does not (a T), or where the part has
                               a sharp concave edge (an L), the box following the part's
                               cross-sections is tried (:func:`_start`); 0: always the
                               straight box. Both already cover the part, so the reverse term
                               is off from them
    fold_free_refit : bool     where the result still folds after the untangle and the last
                               level's start does not, fit that level again from its start
                               with steps that fold nothing new (:func:`_fold_free_step`) and
                               keep whichever folds less
    fold_free_restart : tuple  (iterations, rigidity_start, rigidity_end): where the result
                               still folds after the refit, fit the template once more
                               straight from the start placement with fold-free steps, and
                               keep that if it folds less and lies no farther than twice
                               from the part; the same fit from the box mapped onto the
                               outline is all a flat part gets where its outline is
                               star-shaped and not its box; () turns both off
    sharp_edges : tuple        (angle, weight): in that restart (not for flat parts), points on
                               the part's edges whose faces turn by more than ``angle``
                               degrees pull their nearest template vertex where the template
                               is more than two sample spacings away (the L's outer corner);
                               () turns it off
    min_thickness : float      the registration box's smallest edge, as a fraction of its
                               largest: the template squashed thinner than about 3e-3 has
                               reflected ACAP features at its corners (det <= 0) before any
                               fitting, so flat parts are registered onto a box this thick
                               (their Chamfer distance is then about half of it)
    max_uncovered : float      where the fit from the bent or profile start leaves 1% of the
                               part's samples farther than this (over the diagonal) from its
                               nearest vertex (a branch the centre curve missed), the part is
                               fitted from the box too and the fit covering more is kept
                               (good fits: 0.015-0.03, a caster stem's post left bare: 0.14)
    seed : int                 sampling seed (results are deterministic)
    report_samples : int       surface samples per side for the quality report
    """

    levels: tuple = ((15, 25, 2.0, 0.1), (30, 8, 0.3, 0.1))
    samples: int = 30000
    reverse_samples: int = 3000
    reverse_weight: float = 1.0
    min_facing: float = 0.3
    local_model: str = "affine"
    bent_start: float = 0.9
    fold_free_refit: bool = True
    fold_free_restart: tuple = (30, 2.0, 0.05)
    sharp_edges: tuple = (45.0, 0.3)
    min_thickness: float = 4e-3
    max_uncovered: float = 0.05
    seed: int = 0
    report_samples: int = 10000


@dataclass
class Registration:
    """A registered template and how well it fits.

    Attributes
    ----------
    vertices : (5402, 3) float   the deformed template, in the part's coordinates
    box : Box                    the part's OBB the template started from
    report : dict                :func:`quality_report` plus cleaning and timing notes
    """

    vertices: np.ndarray
    box: obb.Box
    report: dict = field(default_factory=dict)
