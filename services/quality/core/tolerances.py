"""Named numerical tolerances of the quality core, all relative to the data's own scale.

``scale`` below is always the largest primitive wrench norm of the grasp (newtons, with torque rows
already multiplied by rho), so every test is invariant under a change of units.
"""

from __future__ import annotations

#: The origin counts as strictly inside a GWS when its distance to the nearest facet exceeds
#: ``FORCE_CLOSURE_REL * scale``. Below it the grasp is not force closure and Q is reported as 0
#: (one-sided grasps give about -3e-16 * scale from Qhull; this also clamps those).
FORCE_CLOSURE_REL = 1e-9

#: The primitive wrenches span R^6 only when the smallest singular value of the (N, 6) wrench matrix
#: exceeds ``RANK_REL * largest singular value``; otherwise the GWS is flat (QH6154 in Qhull).
RANK_REL = 1e-9

#: A face direction whose part orthogonal to the directions already chosen is shorter than
#: ``CANDIDATE_REL`` times its length is linearly dependent on them: that candidate is dropped (every
#: facet also has a representation by independent face directions).
CANDIDATE_REL = 1e-9

#: A contact force shorter than ``ZERO_FORCE_REL * largest force`` (or exactly zero) is treated as
#: "no force": the contact then needs a ``normal`` for case A and drops out of case B.
ZERO_FORCE_REL = 1e-12

#: A facet candidate passes a contact's supporting-face test u.phi >= 0 when
#: u.phi >= -VALID_REL * |u| (|phi| = 1). Generous on purpose: the test only prunes, and keeping a
#: non-facet direction is harmless because h(u) >= Q for every unit u.
VALID_REL = 1e-7
