"""The inference path (FastEncoder) against the reference forward, on the committed checkpoints."""

from pathlib import Path

import numpy as np
import pytest
import torch

from bevenv.agents.perception.backbone import images_to_tensor
from bevenv.agents.perception.bevformer import OUTSIDE, chunk_size, pillar_projections, sampling_plan
from bevenv.agents.perception.checkpoint import model_from_checkpoint
from bevenv.agents.perception import onnx_runtime
from bevenv.agents.perception.fast import FastEncoder, fold_batchnorm
from bevenv.agents.perception.model import MapModel
from bevenv.camera import CameraRig

from perception_tiny import tiny

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
NAMES = ("maptr", "maptrv2", "maptrv2-cl", "streammapnet")
RUNTIMES = ("torch", pytest.param("onnxruntime", marks=pytest.mark.skipif(not onnx_runtime.available(), reason=onnx_runtime.INSTALL_HINT)))


def _inputs(cfg, batch: int, seed: int = 0):
    rig = CameraRig().with_size(cfg.image_size)
    rng = np.random.default_rng(seed)
    w, h = cfg.image_size
    images = images_to_tensor(rng.integers(0, 256, (batch, cfg.num_cameras, h, w, 3), dtype=np.uint8))
    intr = torch.as_tensor(np.stack([rig.intrinsics()] * batch))
    c2e = torch.as_tensor(np.stack([rig.cam_to_ego()] * batch))
    return images, intr, c2e


@pytest.mark.parametrize("runtime", RUNTIMES)
@pytest.mark.parametrize("name", NAMES)
def test_fast_encoder_reproduces_the_reference_forward(name, runtime):
    """Batch 2, one item with memory and one without, then batch 1 as a first frame (no
    memory at all): BEV (and LSS depth) to float rounding."""
    model, cfg, _ = model_from_checkpoint(CHECKPOINTS / f"{name}.pt")
    encoder = FastEncoder(model, runtime=runtime)
    images, intr, c2e = _inputs(cfg, 2)
    memory = torch.randn(2, cfg.channels, cfg.bev_h, cfg.bev_w, generator=torch.Generator().manual_seed(1))
    for args in ((images, intr, c2e, memory, torch.tensor([True, False])), (images[:1], intr[:1], c2e[:1])):
        with torch.no_grad():
            ref = model.encode(*args)
        out = encoder.encode(*args)
        assert set(out) == set(ref)
        for key in ref:
            scale = ref[key].abs().max().item()
            assert scale > 0.1  # a real output, not zeros on both sides
            torch.testing.assert_close(out[key], ref[key], rtol=1e-4, atol=1e-4 * scale)


def test_fast_encoder_names_the_runtimes_and_precisions_it_accepts(monkeypatch):
    model = MapModel(tiny("maptr")).eval()
    with pytest.raises(ValueError, match="runtime must be one of"):
        FastEncoder(model, runtime="tensorrt")
    with pytest.raises(ValueError, match="float32 only"):
        FastEncoder(model, "bfloat16", runtime="onnxruntime")
    monkeypatch.setattr(onnx_runtime, "available", lambda: False)
    with pytest.raises(ImportError, match=r"pip install 'bevenv\[onnx\]'"):
        FastEncoder(model, runtime="onnxruntime")


def test_fast_encoder_per_item_rigs_and_first_frame():
    """Different rigs per item take the per-item branch; without memory it runs as a first frame."""
    torch.manual_seed(0)
    model = MapModel(tiny("maptr")).eval()
    images, intr, c2e = _inputs(model.cfg, 2)
    c2e[1, :, 0, 3] += 0.3  # the second item's cameras sit 0.3 m to the side
    with torch.no_grad():
        ref = model.encode(images, intr, c2e)["bev"]
    torch.testing.assert_close(FastEncoder(model).encode(images, intr, c2e)["bev"], ref, rtol=1e-4, atol=1e-5)


def test_fold_batchnorm_keeps_the_backbone_output():
    model, cfg, _ = model_from_checkpoint(CHECKPOINTS / "maptr.pt")
    images, _, _ = _inputs(cfg, 1)
    x = images.flatten(0, 1)
    folded = fold_batchnorm(model.backbone)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.backbone.modules())  # the original is untouched
    with torch.no_grad():
        torch.testing.assert_close(folded(x), model.backbone(x), rtol=1e-4, atol=1e-4)


def test_fast_encoder_refuses_a_training_model():
    with pytest.raises(ValueError, match="eval mode"):
        FastEncoder(MapModel(tiny("maptr")))


def test_sampling_plan_holds_every_visible_pillar_point_once():
    cfg = tiny("streammapnet")
    rig = CameraRig().with_size(cfg.image_size)
    ref, valid = pillar_projections(cfg, rig.intrinsics(), rig.cam_to_ego())
    plan = sampling_plan(ref, valid)
    used = plan.used.bool()
    z = valid.shape[2]
    cams = plan.camera.repeat_interleave(plan.ref.shape[1])[used].numpy()
    points = plan.point[used].numpy()
    expected = set(zip(*np.nonzero(valid.reshape(valid.shape[0], -1))))
    got = list(zip(cams, points))
    assert len(got) == len(set(got)) == len(expected) and set(got) == expected
    np.testing.assert_array_equal(plan.cell[used].numpy(), points // z)
    np.testing.assert_allclose(plan.ref.reshape(-1, 2)[used].numpy(), ref[cams, points // z, points % z])
    assert (plan.ref.reshape(-1, 2)[~used] == OUTSIDE).all()
    np.testing.assert_array_equal(plan.hits.numpy(), np.maximum(valid.any(-1).sum(0), 1))


def test_chunk_size():
    # the smallest camera's count, unless that would split the largest into more than 4 chunks
    assert chunk_size(np.array([700, 1000, 2000])) == 700
    assert chunk_size(np.array([100, 2000])) == 500
    assert chunk_size(np.array([0, 0])) == 1


def test_bfloat16_backbone_is_close_but_not_float_tolerance():
    """The opt-in precision: within 5 % of the BEV's scale, and really reduced (not float32)."""
    model, cfg, _ = model_from_checkpoint(CHECKPOINTS / "streammapnet.pt")
    images, intr, c2e = _inputs(cfg, 1)
    ref = FastEncoder(model).encode(images, intr, c2e)["bev"]
    out = FastEncoder(model, precision="bfloat16").encode(images, intr, c2e)["bev"]
    err = (out - ref).abs().max().item() / ref.abs().max().item()
    assert out.dtype == torch.float32 and 1e-5 < err < 0.05
    with pytest.raises(ValueError, match="precision"):
        FastEncoder(model, precision="float16")
