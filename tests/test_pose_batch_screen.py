"""The vectorised per-frame pieces of lps.pose.solve_batch against their one-frame originals."""

import numpy as np
import pytest

from lps.conventions import project, rotation_from_euler
from lps.errors import ConfigError, LpsError
from lps.pose import _degeneracy, _degenerate_frames, _valid_noise
from lps.pose.crb import image_jacobian, image_jacobians, information_matrices, invert_free, invert_free_batch

H = 2.6
B = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])


def _frames(rng, F=8):
    R = [rotation_from_euler(*rng.normal(0, 0.1, 2), rng.uniform(-np.pi, np.pi)) for _ in range(F)]
    t = np.column_stack([rng.uniform(0, 2, F), rng.uniform(0, 2, F), rng.uniform(0, 0.5, F)])
    return np.array([project(B, t[f], R[f], H) for f in range(F)]), t, np.array(R)


def test_degenerate_frames_agree_with_degeneracy():
    rng = np.random.default_rng(5)
    P, _, _ = _frames(rng)
    P[2, 1] = P[2, 0]                                 # two image points the same
    P[5] = np.linspace(0, 1, 4)[:, None] * [1.0, 0.5]  # collinear image points
    got = _degenerate_frames(B, P, H)
    want = [_degeneracy(B, P[f], H, np.arange(4)) is not None for f in range(len(P))]
    assert got.tolist() == want and sum(want) == 2
    collinear = B.copy()
    collinear[:, 1] = collinear[:, 0]
    assert _degenerate_frames(collinear, P, H).all()


def test_valid_noise_agrees_with_information_matrices():
    S = np.broadcast_to(np.diag([1e-6, 2e-6]), (5, 4, 2, 2)).copy()
    S[1, 2, 0, 1] = 5e-7                 # not symmetric
    S[3, 0] = -S[3, 0]                   # not positive definite
    S[4, 3] = np.nan                     # a NaN row of a missing point is fine
    masks = np.ones((5, 4), bool)
    masks[4, 3] = False
    want = []
    for f in range(5):
        try:
            information_matrices(S[f][masks[f]], int(masks[f].sum()))
            want.append(True)
        except ConfigError:
            want.append(False)
    assert _valid_noise(S, masks).tolist() == want == [True, False, True, False, True]


def test_image_jacobians_and_invert_free_batch_equal_one_frame():
    rng = np.random.default_rng(7)
    _, t, R = _frames(rng)
    G = image_jacobians(B, t, R, H)
    for f in range(len(t)):
        assert np.allclose(G[f], image_jacobian(B, t[f], R[f], H), rtol=1e-13, atol=1e-15)
    J = np.einsum("fnai,fnaj->fij", G, G) * 1e6
    J[3] = 0.0                                       # unobservable
    C = invert_free_batch(J, (3, 4))
    for f in range(len(t)):
        if f == 3:
            assert C[f] is None
            with pytest.raises(LpsError):
                invert_free(J[f], (3, 4))
        else:
            assert np.allclose(C[f], invert_free(J[f], (3, 4)), rtol=1e-9, atol=0)
