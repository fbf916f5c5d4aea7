"""Optimisation profiles: how the whole-body optimisation runs. ``paper``: 800 + 700 Adam iterations at lr 0.01 over
the full vertex set, as published. ``fast`` (the default): lr 0.02, at most 300 + 200 iterations that stop when the
objective stops improving, subset skinning of only the vertices the losses read, stage 1 held on the floor
(docs/decisions/wholebody-floored-stage1.md) and a hand-contact stage (docs/decisions/wholebody-contact-stage.md)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Profile:
    """How the optimisation is run; the objective is the same for every profile, but ``floored`` makes its floor
    term a constraint and ``balance`` off leaves out the standing terms."""

    name: str
    lr: float
    stage1_iterations: int
    stage2_iterations: int
    early_stop: bool = False
    min_iterations: int = 40
    check_every: int = 10
    rel_tol: float = 1e-3  # stop when every sample's loss moved by less than this fraction over check_every steps
    subset: bool = False
    contact_iterations: int = 0
    stage2_solver: str = "adam"  # or "gauss_newton": the arm and fingers fitted to the guide in a few damped
    # Gauss–Newton iterations (service/core/wholebody/hand_fit.py)
    compiled: bool = False  # stage 1 by the compiled objective and its written-out gradient
    # (service/core/wholebody/compiled_stage1.py; needs ``subset`` and the CPU), the same terms as torch's
    floored: bool = False  # stage 1 holds the lowest vertex on z = 0 instead of weighing |lowest z| by 1
    balance: bool = True  # stage 1 also keeps the body standing: balanced, legs and soles on the floor, the trunk
    # not folded, the head out of the receptacle (docs/decisions/wholebody-balance.md); off: the published objective

    def capped(self, max_iterations: int | None) -> Profile:
        """The profile with each stage capped at ``max_iterations`` (None: unchanged)."""
        if max_iterations is None:
            return self
        m = max(1, int(max_iterations))
        from dataclasses import replace

        return replace(self, stage1_iterations=min(self.stage1_iterations, m),
                       stage2_iterations=min(self.stage2_iterations, m),
                       contact_iterations=min(self.contact_iterations, m), min_iterations=min(self.min_iterations, m))


PROFILES: dict[str, Profile] = {
    "paper": Profile("paper", lr=0.01, stage1_iterations=800, stage2_iterations=700),
    "fast": Profile("fast", lr=0.02, stage1_iterations=300, stage2_iterations=200, early_stop=True, subset=True,
                    contact_iterations=24, floored=True, stage2_solver="gauss_newton", compiled=True),
}


def get_profile(name: str | Profile) -> Profile:
    """The named profile (a :class:`Profile` passes through: evals run variants of the named ones)."""
    from service.core.errors import CoreError

    if isinstance(name, Profile):
        return name
    if name not in PROFILES:
        raise CoreError(f"unknown optimisation profile {name!r}; known: {sorted(PROFILES)}", field="profile",
                        code="unknown_profile")
    return PROFILES[name]
