"""BEV grid conventions, the ego-motion warp, LSS frustum geometry, BEVFormer projections."""

import numpy as np
import torch
import torch.nn as nn

from bevenv.agents.perception.bevformer import pillar_projections
from bevenv.agents.perception.config import get_config
from bevenv.agents.perception.grid import BevGrid, rasterise, warp_bev
from bevenv.agents.perception.lss import LiftSplat, depth_targets, feature_pixel_centres, frustum_cells
from bevenv.camera import CameraRig, project, unproject
from bevenv.frames import apply, relative_pose

from perception_tiny import one_thread, tiny  # noqa: F401  (one_thread: autouse fixture)


def test_grid_convention():
    g = BevGrid.from_config(get_config("maptrv2"))  # 60 x 30 cells of 1 m
    centres = g.cell_centres()
    assert np.allclose(centres[0, 0], [-14.5, 29.5])  # row 0 front, column 0 left
    assert np.allclose(centres[-1, -1], [14.5, -29.5])
    row, col, inside = g.cell_index(np.array([0.2, -15.0, 15.0]), np.array([-0.2, 29.99, 0.0]))
    assert row.tolist()[:2] == [30, 0] and col.tolist()[:2] == [15, 0] and inside.tolist() == [True, True, False]
    uv = g.normalise(np.array([[-15.0, 30.0], [15.0, -30.0]]))
    assert np.allclose(uv, [[0, 0], [1, 1]])
    assert np.allclose(g.denormalise(uv), [[-15.0, 30.0], [15.0, -30.0]])
    mask = rasterise(np.array([[[0.5, 10.0], [0.5, -10.0]]]), np.array([0]), (0, 1), g)
    assert mask[0, 20:40, 15].all() and mask[0].sum() == mask[0, :, 15].sum() and mask[1].sum() == 0


def _blob(g: BevGrid, row: int, col: int) -> torch.Tensor:
    x = torch.zeros(1, 1, g.h, g.w)
    x[0, 0, row, col] = 1.0
    return x


def test_warp_moves_a_blob_where_the_pose_says():
    g = BevGrid.from_config(get_config("maptrv2"))
    prev = _blob(g, 20, 15)  # the cell centred at x = 0.5, y = 9.5 in the previous ego frame
    # highway-env world: heading 0 points along +x; the ego drives 5 m forward.
    rel = relative_pose(np.array([0.0, 0.0, 0.0]), np.array([5.0, 0.0, 0.0]))
    warped, valid = warp_bev(prev, torch.as_tensor(rel)[None], g)
    assert np.unravel_index(int(warped[0, 0].argmax()), (g.h, g.w)) == (25, 15)  # now 5 m closer: y = 4.5
    assert float(warped.max()) > 0.99
    assert valid[0, 0, 5:].all() and not valid[0, 0, :5].any()  # the front 5 m are new
    # A turn and a sideways shift: the blob lands in the cell relative_pose sends its centre to.
    prev_pose, pose = np.array([3.0, -2.0, 0.4]), np.array([7.0, 1.0, 0.75])
    rel = relative_pose(prev_pose, pose)
    src = g.cell_centres()[30, 10]
    dst = apply(rel, src[None])[0]
    r, c, inside = g.cell_index(dst[:1], dst[1:])
    assert inside[0]
    warped, _ = warp_bev(_blob(g, 30, 10), torch.as_tensor(rel)[None], g)
    peak = np.unravel_index(int(warped[0, 0].argmax()), (g.h, g.w))
    assert abs(peak[0] - r[0]) <= 1 and abs(peak[1] - c[0]) <= 1


def test_lss_frustum_point_lands_in_the_hand_computed_cell():
    cfg = get_config("maptrv2")
    rig = CameraRig().with_size(cfg.image_size)
    intr, c2e = rig.intrinsics(), rig.cam_to_ego()
    fh, fw = cfg.feat_size
    s, d_bins = cfg.feat_stride, cfg.num_depth_bins
    k, a, b, d = 0, fh - 3, fw // 2 + 3, 7  # CAM_FRONT, a pixel below the horizon, depth bin 7
    lo, _, step = cfg.depth_range
    depth = lo + (d + 0.5) * step
    u, v = b * s + (s - 1) / 2, a * s + (s - 1) / 2
    assert np.allclose(feature_pixel_centres(cfg)[a, b], [u, v])
    x, y, z = unproject(np.array([u, v]), np.array(depth), intr[k], c2e[k])
    dx, dy = cfg.cell_size
    row, col = int(np.floor((30.0 - y) / dy)), int(np.floor((x + 15.0) / dx))
    assert y > 0 and abs(x) < 15 and -2 < z < 4
    idx = frustum_cells(cfg, intr, c2e)
    hit = np.flatnonzero(idx["prob_index"] == ((k * d_bins + d) * fh + a) * fw + b)
    assert len(hit) == 1 and idx["cell"][hit[0]] == row * cfg.bev_w + col
    assert idx["feat_index"][hit[0]] == (k * fh + a) * fw + b
    # Splat end to end: only that pixel has context and its depth is certain -> only that cell is lit.
    lss = LiftSplat(cfg)

    class Fixed(nn.Module):
        def forward(self, x):
            out = torch.zeros(6, d_bins + cfg.channels, fh, fw)
            out[:, :d_bins] = -30.0
            out[k, d, a, b] = 30.0
            out[k, d_bins:, a, b] = 1.0
            return out

    lss.depthnet = Fixed()
    bev, _ = lss(torch.zeros(1, 6, cfg.feat_channels, fh, fw), torch.as_tensor(intr)[None], torch.as_tensor(c2e)[None])
    lit = torch.nonzero(bev[0, 0] > 0.5).tolist()
    assert lit == [[row, col]]
    assert float(bev[0, 0].sum()) < 1.0 + 1e-3


def test_depth_targets_are_histograms():
    cfg = tiny("maptrv2")  # bins of 4 m from 1 m
    depth = torch.zeros(1, 6, 32, 64)
    depth[..., :2, :] = 0.0  # sky -> last bin
    depth[..., 2:, :] = 6.0  # bin 1
    t = depth_targets(depth, cfg)
    assert t.shape == (1, 6, cfg.num_depth_bins, 8, 16)
    assert torch.allclose(t.sum(2), torch.ones(1, 6, 8, 16))
    assert float(t[0, 0, -1, 0, 0]) == 0.5 and float(t[0, 0, 1, 0, 0]) == 0.5 and float(t[0, 0, 1, 1, 0]) == 1.0


def test_pillar_projection_matches_the_camera_model():
    cfg = get_config("maptr")
    rig = CameraRig().with_size(cfg.image_size)
    intr, c2e = rig.intrinsics(), rig.cam_to_ego()
    ref, valid = pillar_projections(cfg, intr, c2e)
    g = BevGrid.from_config(cfg)
    cell = 15 * cfg.bev_w + 16  # x = 1.5, y = 14.5: straight ahead
    pt = np.array([*g.cell_centres().reshape(-1, 2)[cell], 0.0])
    pix, z = project(pt, intr[0], c2e[0])
    w, h = cfg.image_size
    assert valid[0, cell, 0] and not valid[3, cell, 0]  # the front camera sees it, the back one not
    assert np.allclose(ref[0, cell, 0], [(pix[0] + 0.5) / w * 2 - 1, (pix[1] + 0.5) / h * 2 - 1], atol=1e-5)


def test_lss_batch_with_two_rigs_equals_one_at_a_time():
    torch.manual_seed(0)
    cfg = tiny("maptrv2")
    lss = LiftSplat(cfg).eval()
    rig = CameraRig().with_size(cfg.image_size)
    intr = torch.as_tensor(rig.intrinsics())
    c2e = torch.as_tensor(rig.cam_to_ego())
    c2e_b = c2e.clone()
    c2e_b[:, 2, 3] += 0.3  # cameras mounted higher
    fh, fw = cfg.feat_size
    feats = torch.randn(2, 6, cfg.feat_channels, fh, fw)
    both, _ = lss(feats, torch.stack([intr, intr]), torch.stack([c2e, c2e_b]))
    with torch.no_grad():  # the chunked inference path
        one, _ = lss(feats[:1], intr[None], c2e[None])
        two, _ = lss(feats[1:], intr[None], c2e_b[None])
    assert torch.allclose(both[0], one[0], atol=1e-5) and torch.allclose(both[1], two[0], atol=1e-5)
    assert not torch.allclose(one[0], lss(feats[1:], intr[None], c2e[None])[0][0].detach(), atol=1e-3)
