import pytest
import torch

from bevenv.agents.perception.config import CONFIG_NAMES, MapModelConfig, get_config
from bevenv.agents.perception.model import MapModel
from bevenv.camera import CameraRig
from bevenv.types import MapClass

from perception_tiny import one_thread, tiny  # noqa: F401  (one_thread: autouse fixture)


def test_named_configs_and_paper_sizes():
    assert set(CONFIG_NAMES) == {"maptr", "maptrv2", "maptrv2-cl", "streammapnet"}
    assert (get_config("maptr").pv2bev, get_config("maptr").temporal) == ("bevformer", "tsa")
    assert (get_config("maptrv2").pv2bev, get_config("maptrv2").temporal) == ("lss", "none")
    assert int(MapClass.CENTERLINE) in get_config("maptrv2-cl").classes
    assert int(MapClass.CENTERLINE) not in get_config("maptrv2").classes
    assert get_config("streammapnet").temporal == "stream"
    for name in ("maptr", "maptrv2", "maptrv2-cl"):
        p = get_config(name, paper=True)
        assert (p.bev_h, p.bev_w, p.channels, p.decoder_layers) == (200, 100, 256, 6)
        assert p.cell_size == pytest.approx((0.3, 0.3))
    assert (get_config("streammapnet", paper=True).bev_h, get_config("streammapnet", paper=True).bev_w) == (100, 50)
    cpu = get_config("maptrv2")
    assert cpu.cell_size == pytest.approx((30.0 / cpu.bev_w, 60.0 / cpu.bev_h))


def test_dict_round_trip_and_validation():
    cfg = get_config("maptrv2-cl", bev_h=40, loss={"nll": 0.25})
    d = cfg.to_dict()
    assert all(not isinstance(v, tuple) for v in d.values())  # plain lists: weights_only-safe
    assert MapModelConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown map config"):
        get_config("maptr3")
    with pytest.raises(ValueError, match="tsa"):
        MapModelConfig(pv2bev="lss", temporal="tsa")
    with pytest.raises(ValueError, match="unknown config keys"):
        MapModelConfig.from_dict({**d, "bogus": 1})


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_shapes_for_every_config(name):
    torch.manual_seed(0)
    cfg = tiny(name)
    model = MapModel(cfg).eval()
    rig = CameraRig().with_size(cfg.image_size)
    b = 2
    imgs = torch.rand(b, 6, 3, cfg.image_size[1], cfg.image_size[0]) - 0.5
    intr = torch.as_tensor(rig.intrinsics())[None].expand(b, -1, -1, -1)
    c2e = torch.as_tensor(rig.cam_to_ego())[None].expand(b, -1, -1, -1)
    with torch.no_grad():
        out = model.encode(imgs, intr, c2e)
        assert out["bev"].shape == (b, cfg.channels, cfg.bev_h, cfg.bev_w)
        if cfg.pv2bev == "lss":
            assert out["depth_logits"].shape == (b, 6, cfg.num_depth_bins, *cfg.feat_size)
        if cfg.temporal_model:  # memory in, same shapes out
            out = model.encode(imgs, intr, c2e, memory=out["bev"], memory_valid=torch.tensor([True, False]))
            assert out["bev"].shape == (b, cfg.channels, cfg.bev_h, cfg.bev_w)
        dec = model.decode(out["bev"])
    assert len(dec) == cfg.decoder_layers
    last = dec[-1]
    assert last["logits"].shape == (b, cfg.num_queries, cfg.num_classes)
    assert last["points"].shape == (b, cfg.num_queries, cfg.num_points, 2)
    assert last["log_scale"].shape == (b, cfg.num_queries, cfg.num_points, 2)
    assert ((last["points"] >= 0) & (last["points"] <= 1)).all()
