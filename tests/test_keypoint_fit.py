"""Fitting the built-in hand to 21 keypoints (the MANO-free route for InterHand-style joints):
joints of a hand of other proportions, in smooth random in-limit motion with 1 mm of noise,
are fitted within 5 mm, inside the joint limits and without frame-to-frame flips."""

from __future__ import annotations

import numpy as np
import torch

from cgen_tool.hand.fit import bone_lengths, fit_keypoints
from cgen_tool.hand.model import HandModel

FRAMES = 20


def fitted_keypoints(hand: HandModel, fit) -> np.ndarray:
    """``[F, 21, 3]`` the keypoints of the fitted hand."""
    t = lambda a: torch.as_tensor(a, dtype=hand.dtype)  # noqa: E731
    with torch.no_grad():
        return hand.skin(t(fit.pose), t(fit.shape)[None], t(fit.trans)).keypoints.double().numpy()


def test_keypoints_of_another_subject_are_fitted_within_5_mm_inside_the_limits():
    hand = HandModel.builtin("right")
    generator = torch.Generator().manual_seed(1)
    subject = torch.tensor([[0.9, 0.3, 0.8, 0.2, 0.9, 0.4]], dtype=hand.dtype)     # other phenotypes
    ends = hand.project_to_limits(torch.randn(2, 48, generator=generator) * 0.35)
    t = torch.linspace(0, 1, FRAMES)[:, None]
    pose = hand.project_to_limits((1 - t) * ends[0] + t * ends[1])
    trans = torch.tensor([0.1, 0.2, -0.1]) + t * torch.tensor([0.0, 0.05, 0.02])
    with torch.no_grad():
        truth = hand.skin(pose, subject, trans).keypoints.double().numpy()
    noisy = truth + np.random.default_rng(0).normal(0.0, 0.001, truth.shape)
    valid = np.ones(truth.shape[:2], bool)
    valid[3, 5] = valid[7, 0] = False                                   # a missing knuckle, a missing wrist
    fit = fit_keypoints(hand, noisy, valid)
    fitted = fitted_keypoints(hand, fit)
    error_mm = np.linalg.norm(fitted - truth, axis=-1).mean() * 1e3
    assert error_mm < 5.0, error_mm
    assert hand.limits.contains(hand.angles(torch.as_tensor(fit.pose, dtype=hand.dtype)), tol=1e-4).all()
    step = np.abs(np.diff(fit.pose[:, 3:], axis=0)).max()                # no flips: steps like the motion's
    assert step < 3 * np.abs(np.diff(pose[:, 3:].numpy(), axis=0)).max() + 0.02, step
    lengths = bone_lengths(torch.as_tensor(fitted))
    assert torch.allclose(lengths, bone_lengths(torch.as_tensor(truth)), atol=0.004)    # the subject's proportions


def test_keypoints_of_the_synthetic_mano_hand_are_fitted_within_5_mm(mano_dir):
    """Joints made by another hand model (the tests' synthetic MANO, its own shape space, random
    in-limit poses moving smoothly) are fitted by the built-in hand within 5 mm, in its limits."""
    from cgen_tool.hand.mano import load_mano_asset

    mano = HandModel(load_mano_asset(mano_dir, "right"))
    hand = HandModel.builtin("right")
    generator = torch.Generator().manual_seed(5)
    ends = mano.project_to_limits(torch.randn(2, 48, generator=generator) * 0.35)
    t = torch.linspace(0, 1, FRAMES)[:, None]
    pose = mano.project_to_limits((1 - t) * ends[0] + t * ends[1])
    betas = torch.randn(1, 10, generator=generator) * 1.5
    with torch.no_grad():
        truth = mano.skin(pose, betas, torch.tensor([[0.0, 0.1, 0.3]])).keypoints.double().numpy()
    fit = fit_keypoints(hand, truth)
    assert fit.error_m.mean() < 0.005
    fitted = fitted_keypoints(hand, fit)
    error_mm = np.linalg.norm(fitted - truth, axis=-1).mean() * 1e3
    assert error_mm < 5.0, error_mm
    assert hand.limits.contains(hand.angles(torch.as_tensor(fit.pose, dtype=hand.dtype)), tol=1e-4).all()
    step = np.abs(np.diff(fit.pose[:, 3:], axis=0)).max()
    assert step < 3 * np.abs(np.diff(pose[:, 3:].numpy(), axis=0)).max() + 0.02, step
