"""The keypoint loss over the poses a view cannot tell apart: its minimum over the admissible assignments."""

import numpy as np
import torch

from xray6d.model.config import HYP
from xray6d.model.loss import PoseLoss
from xray6d.model.network import NetConfig, YoloPose


def _setup(seed=0):
    torch.manual_seed(seed)
    model = YoloPose(NetConfig("n", 1, 1, (((12, 12), (20, 20), (30, 30)),) * 3)).train()
    raw = model(torch.rand(2, 1, 96, 96))
    rng = np.random.default_rng(seed)

    def box(cx, cy, s):
        corners = [[cx + dx * s, cy + dy * s * 0.8] for dx in (-1, 1) for dy in (-1, 1) for _ in (0, 1)]
        return np.vstack([[cx, cy], corners]) + rng.normal(0, 0.5, (9, 2))

    return model, raw, box


def _targets(arrangements):
    """One object in image 0 with the given (G, 9, 2) arrangements, centroid from the first."""
    a = np.asarray(arrangements, np.float32)
    t = np.zeros((1, 2 + 18 * len(a)), np.float32)
    t[0, 2:] = a.reshape(-1)
    return torch.from_numpy(t)


def _descend(loss, raw, targets, steps=300):
    """The raw outputs after ``steps`` of Adam on ``loss`` against ``targets``, from ``raw``."""
    p = [r.detach().clone().requires_grad_(True) for r in raw]
    opt = torch.optim.Adam(p, 0.05)
    for _ in range(steps):
        total, _ = loss(p, targets)
        opt.zero_grad()
        total.backward()
        opt.step()
    return p


def test_the_loss_is_the_smallest_over_the_admissible_targets_whatever_their_order_or_padding():
    model, raw, box = _setup()
    loss = PoseLoss(model, HYP)
    x = box(40, 44, 14)
    # The same centroid, the corners in another order (what a symmetry or the mirror in depth does).
    y = x.copy()
    y[1:] = x[1:][::-1]
    _, one_x = loss(raw, _targets([x]))
    _, one_y = loss(raw, _targets([y]))
    _, both = loss(raw, _targets([x, y]))
    _, swapped = loss(raw, _targets([y, x]))
    _, padded = loss(raw, _targets([x, x, x]))
    # The cells assigned come from the first arrangement's centroid and extent, which x and y share.
    torch.testing.assert_close(both, swapped)
    torch.testing.assert_close(padded, one_x)
    assert both[0] <= min(one_x[0], one_y[0]) + 1e-7
    assert one_x[0] != one_y[0]


def test_a_prediction_pulled_to_either_target_is_not_pulled_to_their_midpoint():
    """Gradient descent on the raw outputs under two admissible targets ends on one of them, where an L1 loss
    against their average (the effect of hard targets that flip between near-identical images) ends between:
    measured by the minimum-over-targets loss, the first ends at a fifth of the second or less."""
    model, raw, box = _setup(1)
    loss = PoseLoss(model, {**HYP, "obj": 0.0, "cls": 0.0})
    x = box(48, 48, 16)
    y = x.copy()
    y[1:] = x[1:][::-1]

    def descend(targets):
        return loss(_descend(loss, raw, targets), _targets([x, y]))[1][0]

    either = descend(_targets([x, y]))
    midpoint = descend(_targets([(x + y) / 2]))
    assert either < 0.2 * midpoint, (either, midpoint)


def test_a_true_target_weighed_beside_the_set_settles_on_a_member_where_the_image_cannot_tell():
    """The zoom-in stage's loss (``first_weight`` w): the true pose's L1 beside the smallest over the whole
    frame's set. One cell sees two objects alike in the image whose true poses are the two members x and y (a
    network not yet reading the balls): on the true poses alone (w = 1) descent ends between them, with the set
    beside them (w = 0.33) on one of them; and w = 0 is the minimum alone."""
    model, raw, box = _setup(2)
    x = box(48, 48, 16)
    y = x.copy()
    y[1:] = x[1:][::-1]
    two = torch.cat([_targets([x, x, y]), _targets([y, x, y])])

    def descend(w):
        p = _descend(PoseLoss(model, {**HYP, "obj": 0.0, "cls": 0.0}, first_weight=w), raw, two)
        return PoseLoss(model, {**HYP, "obj": 0.0, "cls": 0.0})(p, _targets([x, y]))[1][0]

    settled, between = descend(0.33), descend(1.0)
    assert settled < 0.2 * between, (settled, between)
    base = PoseLoss(model, HYP)
    only_min = PoseLoss(model, HYP, first_weight=0.0)
    torch.testing.assert_close(base(raw, two)[1], only_min(raw, two)[1])
    # w = 1 is the L1 against the first target alone
    torch.testing.assert_close(PoseLoss(model, HYP, first_weight=1.0)(raw, _targets([y, x, y]))[1][0],
                               base(raw, _targets([y]))[1][0])


def test_fiducial_points_are_scored_as_a_set_and_pulled_onto_distinct_balls():
    """A zoom-in network with 5 extra points: their loss is the same whatever order the balls' targets come in, is
    the smallest over the 120 pairings, skips a class without fiducials (NaN), and descent puts one point on each
    ball, not every point on their mean."""
    torch.manual_seed(0)
    model = YoloPose(NetConfig("n", 1, 1, (((12, 12), (20, 20), (30, 30)),) * 3, extra_kp=5)).train()
    raw = model(torch.rand(1, 1, 96, 96))
    rng = np.random.default_rng(3)
    kp = np.vstack([[48, 48], rng.uniform(36, 60, (8, 2))])
    balls = rng.uniform(38, 58, (5, 2))

    def targets(b):
        t = np.zeros((1, 2 + 18 + 10), np.float32)
        t[0, 2:20] = kp.reshape(-1)
        t[0, 20:] = np.asarray(b, np.float32).reshape(-1)
        return torch.from_numpy(t)

    loss = PoseLoss(model, {**HYP, "obj": 0.0, "cls": 0.0})
    _, a = loss(raw, targets(balls))
    _, b = loss(raw, targets(balls[::-1]))
    _, none = loss(raw, targets(np.full((5, 2), np.nan)))
    _, off = loss(raw, targets(balls + 5.0))
    torch.testing.assert_close(a, b)
    assert none[0] < a[0] < off[0]
    pred = torch.tensor(balls[[2, 0, 4, 1, 3]], dtype=torch.float32)[None] / 8
    assert float(loss.fiducial_l1(pred, torch.tensor(balls, dtype=torch.float32)[None] / 8)) < 1e-6
    end = _descend(loss, raw, targets(balls), steps=400)
    from xray6d.model.network import decode_all

    pts, conf, _ = decode_all(end, model.detect.anchors.detach(), 14)
    # the assigned cells' predictions: those nearest the centroid keypoint
    j = torch.linalg.norm(pts[0, :, 0] - torch.tensor([48.0, 48.0]), dim=1).argmin()
    got = pts[0, j, 9:].detach().numpy()
    nearest = np.linalg.norm(got[:, None] - balls[None], axis=2)
    assert nearest.min(1).max() < 1.0 and len(set(nearest.argmin(1))) == 5, nearest


def test_a_zoom_head_with_extra_points_starts_from_the_first_stages_head():
    """The zoom-in stage's network, its head widened for the fiducials, loaded with the whole-frame stage's weights
    (model.train.head_into) predicts the same box keypoints, confidence and classes as that stage."""
    from xray6d.model.network import decode_all
    from xray6d.model.train import head_into

    anchors = (((12, 12), (20, 20), (30, 30)),) * 3
    torch.manual_seed(1)
    first = YoloPose(NetConfig("n", 1, 2, anchors)).eval()
    zoom = YoloPose(NetConfig("n", 1, 2, anchors, extra_kp=5)).eval()
    zoom.load_state_dict(head_into(first.state_dict(), zoom.state_dict(), zoom.detect))
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        k1, c1, s1 = decode_all(first(x), first.detect.anchors)
        k2, c2, s2 = decode_all(zoom(x), zoom.detect.anchors, 14)
    assert k2.shape[-2] == 14
    torch.testing.assert_close(k2[..., :9, :], k1)
    torch.testing.assert_close(c2, c1)
    torch.testing.assert_close(s2, s1)
