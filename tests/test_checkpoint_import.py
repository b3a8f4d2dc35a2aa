"""Import of the public GLRUN and GIGA-ToF release checkpoint layouts (MODEL.md §3, §4)."""
import argparse

import giga_tof_train
import numpy as np
import pytest
import torch
from giga_tof_train.checkpoint_import import import_checkpoint

from giga_tof_cl.cli import main
from giga_tof_cl.errors import GigaTofError, ModelFileError
from giga_tof_cl.modelfile import load_model

# The public key layouts, written out from MODEL.md (independent of the importer's table).
CONV_BLOCKS = {"down.0": (2, 16, 16), "down.1": (16, 32, 32), "down.2": (32, 64, 64),
               "down.3": (64, 64, 64), "up.0": (128, 64, 64), "up.1": (96, 20, 20),
               "mu_dec0_1": (96, 2, 2)}
RELEASE_EXTRA_CONVS = {"pre_graph": (64, 18, 18)}
RELEASE_LINEAR = {"GIGA.q": (64, 64), "GIGA.k": (64, 64), "GIGA.attn_conf": (49, 1)}


def public_state(release: bool, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = {}
    blocks = {**CONV_BLOCKS, **(RELEASE_EXTRA_CONVS if release else {})}
    for prefix, (cin, cmid, cout) in blocks.items():
        for seq, (i, o) in ((0, (cin, cmid)), (2, (cmid, cout))):
            state[f"{prefix}.seq.{seq}.conv.weight"] = torch.randn(o, i, 3, 3, generator=g) * 0.1
            state[f"{prefix}.seq.{seq}.conv.bias"] = torch.randn(o, generator=g) * 0.1
    if release:
        for prefix, (i, o) in RELEASE_LINEAR.items():
            state[f"{prefix}.weight"] = torch.randn(o, i, generator=g) * 0.1
            state[f"{prefix}.bias"] = torch.randn(o, generator=g) * 0.1
    return state


def save_checkpoint(path, state):
    """torch.save in the public layout, with a real Adam optimizer state after one step."""
    params = [torch.nn.Parameter(t.clone()) for t in state.values()]
    opt = torch.optim.Adam(params, lr=1e-3, weight_decay=1e-5)
    sum(p.sum() for p in params).backward()
    opt.step()
    torch.save({"model_state_dict": state, "optimizer_state_dict": opt.state_dict(),
                "epoch": 42, "loss": torch.tensor(0.0123)}, path)
    return path


@pytest.mark.parametrize("release,arch,count", [(False, "glrun", 279_200),
                                                 (True, "giga-tof", 300_890)])
def test_import_public_layouts(tmp_path, release, arch, count):
    state = public_state(release)
    ckpt = save_checkpoint(tmp_path / "model.pth", state)
    import_checkpoint(ckpt, tmp_path / "out.safetensors")
    tensors, meta = load_model(tmp_path / "out.safetensors")
    assert meta["architecture"] == arch
    assert sum(a.size for a in tensors.values()) == count
    assert meta["input"] == {"scale": 1 / 500, "companding": "sqrt"}
    prov = meta["provenance"]
    assert prov["layout"] == ("giga-tof-release" if release else "glrun-public")
    assert prov["epoch"] == 42 and prov["loss"] == pytest.approx(0.0123)
    assert len(prov["checkpoint_sha256"]) == 64
    # names map onto ours
    np.testing.assert_array_equal(tensors["e3.1.weight"], state["down.3.seq.2.conv.weight"].numpy())
    np.testing.assert_array_equal(tensors["guide.0.bias"], state["up.1.seq.0.conv.bias"].numpy())
    np.testing.assert_array_equal(tensors["mu.1.weight"], state["mu_dec0_1.seq.2.conv.weight"].numpy())
    if release:
        np.testing.assert_array_equal(tensors["ref_graph.1.weight"],
                                      state["pre_graph.seq.2.conv.weight"].numpy())
        np.testing.assert_array_equal(tensors["attn.conf.weight"],
                                      state["GIGA.attn_conf.weight"].numpy())
        np.testing.assert_array_equal(tensors["attn.k.bias"], state["GIGA.k.bias"].numpy())
    model = giga_tof_train.load_model(tmp_path / "out.safetensors")
    x = torch.randn(1, 2, 16, 16)
    with torch.no_grad():
        out = model(x) if arch == "glrun" else model(x, x)
    assert out.shape == x.shape and torch.isfinite(out).all()


def test_subnormals_are_flushed(tmp_path):
    state = public_state(False)
    w = state["down.3.seq.0.conv.weight"]
    w.view(-1)[:100] = 1e-40      # subnormal in float32
    w.view(-1)[100] = -2e-39
    ckpt = save_checkpoint(tmp_path / "m.pth", state)
    meta = import_checkpoint(ckpt, tmp_path / "o.safetensors")
    tensors, _ = load_model(tmp_path / "o.safetensors")
    assert meta["provenance"]["subnormals_flushed"] == 101
    assert np.all(tensors["e3.0.weight"].reshape(-1)[:101] == 0)
    tiny = np.finfo(np.float32).tiny
    for arr in tensors.values():
        assert not np.any((arr != 0) & (np.abs(arr) < tiny))


def test_missing_key_is_named(tmp_path):
    state = public_state(True)
    del state["GIGA.k.weight"]
    ckpt = save_checkpoint(tmp_path / "m.pth", state)
    with pytest.raises(ModelFileError, match=r"lacks key 'GIGA.k.weight' \(expected shape \[64, 64\]\)"):
        import_checkpoint(ckpt, tmp_path / "o.safetensors")
    assert not (tmp_path / "o.safetensors").exists()


def test_wrong_shape_names_key_expected_and_found(tmp_path):
    state = public_state(False)
    state["up.0.seq.0.conv.weight"] = torch.zeros(64, 96, 3, 3)
    ckpt = save_checkpoint(tmp_path / "m.pth", state)
    with pytest.raises(ModelFileError, match=r"'up.0.seq.0.conv.weight': expected shape "
                                             r"\[64, 128, 3, 3\], found \[64, 96, 3, 3\]"):
        import_checkpoint(ckpt, tmp_path / "o.safetensors")
    assert not (tmp_path / "o.safetensors").exists()


def test_unexpected_key_is_named(tmp_path):
    state = public_state(False)
    state["head.extra.weight"] = torch.zeros(3)
    with pytest.raises(ModelFileError, match="unexpected key 'head.extra.weight'"):
        import_checkpoint(save_checkpoint(tmp_path / "m.pth", state), tmp_path / "o.safetensors")


def test_pickled_non_tensor_object_is_refused(tmp_path):
    ckpt = tmp_path / "evil.pth"
    torch.save({"model_state_dict": public_state(False),
                "args": argparse.Namespace(lr=1e-3)}, ckpt)
    with pytest.raises(ModelFileError, match="refusing a pickled object that is not a tensor"):
        import_checkpoint(ckpt, tmp_path / "o.safetensors")
    assert not (tmp_path / "o.safetensors").exists()


def test_not_a_checkpoint(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a zip file at all")
    with pytest.raises(GigaTofError, match="not a readable torch checkpoint"):
        import_checkpoint(bad, tmp_path / "o.safetensors")
    with pytest.raises(GigaTofError, match="does not exist"):
        import_checkpoint(tmp_path / "none.pth", tmp_path / "o.safetensors")


def test_cli_import(tmp_path, capsys):
    ckpt = save_checkpoint(tmp_path / "glrun.pth", public_state(False))
    out = tmp_path / "glrun.safetensors"
    with pytest.raises(SystemExit) as e:
        main(["import", str(ckpt), "-o", str(out)])
    assert e.value.code == 0
    assert "279,200 parameters" in capsys.readouterr().out
    assert load_model(out)[1]["architecture"] == "glrun"

    state = public_state(False)
    del state["down.0.seq.0.conv.bias"]
    bad = save_checkpoint(tmp_path / "bad.pth", state)
    with pytest.raises(SystemExit) as e:
        main(["import", str(bad), "-o", str(tmp_path / "bad.safetensors")])
    assert e.value.code == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "down.0.seq.0.conv.bias" in err and "\n" not in err
