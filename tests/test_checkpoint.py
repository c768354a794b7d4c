"""Checkpoint integrity: the tensor digest written with every checkpoint and checked on load."""

import os
import re

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest
import torch

from dsafe_agents.copilot import Copilot, CopilotConfig
from dsafe_agents.diffusion import UNetConfig
from dsafe_agents.evaluator import Evaluator
from dsafe_agents.models import EncoderConfig, VisualAutoencoder
from dsafe_agents.models.checkpoint import (
    CHECKPOINT_VERSION,
    DIGEST_KEY,
    VERSION_KEY,
    load_checkpoint,
    payload_digest,
    save_checkpoint,
)
from dsafe_agents.policy import POLICY_FORMAT, POLICY_FORMAT_VERSION
from dsafe_agents.shipped import DEFAULTS_DIR

FLIPPED = 64  # bytes flipped inside one weight, the case


@pytest.fixture
def copilot():
    torch.manual_seed(0)
    return Copilot(CopilotConfig(t_obs=4, t_pred=5, use_vision=False, cond_dim=16, obs_hidden=32,
                                 unet=UNetConfig(channels=(16, 32), n_groups=4))).eval()


def _flip_inside(path, tensor: torch.Tensor, n: int = FLIPPED) -> None:
    """Invert ``n`` bytes of ``tensor``'s stored data in the file (found by its leading bytes)."""
    raw = bytearray(path.read_bytes())
    data = tensor.detach().contiguous().numpy().tobytes()
    assert len(data) >= n
    at = raw.find(data[:n])
    assert at > 0 and raw.find(data[:n], at + 1) == -1  # found once: the flip hits that tensor only
    raw[at : at + n] = bytes(b ^ 0xFF for b in raw[at : at + n])
    path.write_bytes(bytes(raw))


def test_flipped_bytes_in_a_weight_are_refused_naming_the_file_and_tensor(tmp_path, copilot):
    p = copilot.save(tmp_path / "cp.pt")
    weight = copilot.unet.final[1].weight
    raw = torch.load(p, weights_only=True)
    assert raw[VERSION_KEY] == CHECKPOINT_VERSION and "unet/final.1.weight" in raw[DIGEST_KEY]["tensors"]
    _flip_inside(p, weight)
    corrupt = torch.load(p, weights_only=True)  # torch itself reads the damaged weight without complaint
    assert not torch.equal(corrupt["unet"]["final.1.weight"], weight)
    with pytest.raises(ValueError, match=r"cp\.pt: corrupt checkpoint: tensor 'unet/final\.1\.weight'"):
        Copilot.load(p)


def test_first_differing_tensor_is_named_and_plain_content_is_covered(tmp_path, copilot):
    p = copilot.save(tmp_path / "cp.pt")
    raw = torch.load(p, weights_only=True)
    names = list(raw[DIGEST_KEY]["tensors"])
    a, b = names[3], names[7]
    for name in (b, a):  # two tensors edited: the error names the first in the file's order
        group, key = name.split("/", 1)
        raw[group][key] = raw[group][key] + 1
    torch.save(raw, tmp_path / "two.pt")  # the stale digest is kept
    with pytest.raises(ValueError, match=rf"two\.pt: corrupt checkpoint: tensor '{re.escape(a)}'"):
        load_checkpoint(tmp_path / "two.pt", POLICY_FORMAT, POLICY_FORMAT_VERSION)
    raw = torch.load(p, weights_only=True)
    raw["config"]["t_pred"] = 50
    torch.save(raw, tmp_path / "cfg.pt")
    with pytest.raises(ValueError, match=r"cfg\.pt: corrupt checkpoint: the non-tensor content"):
        Copilot.load(tmp_path / "cfg.pt")
    raw = torch.load(p, weights_only=True)
    raw["unet"]["extra"] = torch.zeros(2)
    torch.save(raw, tmp_path / "extra.pt")
    with pytest.raises(ValueError, match=r"extra\.pt: corrupt checkpoint: tensor 'unet/extra' is not in"):
        Copilot.load(tmp_path / "extra.pt")
    raw = torch.load(p, weights_only=True)
    last = [n for n in names if n.startswith("unet/")][-1]
    del raw["unet"][last.split("/", 1)[1]]
    torch.save(raw, tmp_path / "missing.pt")
    with pytest.raises(ValueError, match=rf"missing\.pt: corrupt checkpoint: tensor '{re.escape(last)}' .* missing"):
        Copilot.load(tmp_path / "missing.pt")


def test_version_2_needs_a_digest_and_unknown_versions_are_refused(tmp_path, copilot):
    p = copilot.save(tmp_path / "cp.pt")
    raw = torch.load(p, weights_only=True)
    del raw[DIGEST_KEY]
    torch.save(raw, tmp_path / "nodigest.pt")
    with pytest.raises(ValueError, match=r"nodigest\.pt: checkpoint version 2 without a valid sha256 digest"):
        Copilot.load(tmp_path / "nodigest.pt")
    raw = torch.load(p, weights_only=True)
    raw[VERSION_KEY] = 3
    torch.save(raw, tmp_path / "v3.pt")
    with pytest.raises(ValueError, match=r"v3\.pt: checkpoint container version 3"):
        Copilot.load(tmp_path / "v3.pt")


def test_version_1_files_without_a_digest_still_load(tmp_path, copilot):
    assert isinstance(Evaluator.load(DEFAULTS_DIR / "evaluator.pt"), Evaluator)  # shipped as version 1 or 2
    legacy = copilot.to_payload()
    assert VERSION_KEY not in legacy and DIGEST_KEY not in legacy
    torch.save(legacy, tmp_path / "v1.pt")  # what save_checkpoint wrote before the digest
    loaded = Copilot.load(tmp_path / "v1.pt")
    for x, y in zip(loaded.state_dict().values(), copilot.state_dict().values(), strict=True):
        assert torch.equal(x, y)


def test_saving_a_loaded_payload_again_writes_a_fresh_digest(tmp_path, copilot):
    p = copilot.save(tmp_path / "cp.pt")
    payload = load_checkpoint(p, POLICY_FORMAT, POLICY_FORMAT_VERSION)
    assert VERSION_KEY not in payload and DIGEST_KEY not in payload  # the payload as it was saved
    payload["unet"] = {k: v.half() for k, v in payload["unet"].items()}  # e.g. `dsafe ship`'s half precision
    save_checkpoint({**payload, DIGEST_KEY: {"stale": True}}, tmp_path / "half.pt")
    assert Copilot.load(tmp_path / "half.pt").unet.final[1].weight.dtype == torch.float32


def test_digest_covers_dtype_shape_and_odd_tensors(tmp_path):
    base = {"format": "x", "a": torch.zeros(4), "s": torch.tensor(3.0), "e": torch.zeros(0, 2),
            "b": torch.tensor([True, False]), "h": torch.ones(2, dtype=torch.bfloat16)}
    d = payload_digest(base)
    assert set(d["tensors"]) == {"a", "s", "e", "b", "h"}
    assert payload_digest(base) == d  # a fixed order: the same payload, the same digest
    assert payload_digest({**base, "a": torch.zeros(2, 2)})["tensors"]["a"] != d["tensors"]["a"]  # shape
    assert payload_digest({**base, "a": torch.zeros(4, dtype=torch.int32)})["tensors"]["a"] != d["tensors"]["a"]
    enc = VisualAutoencoder(EncoderConfig(latent_dim=4, channels=(4, 4, 4, 4)))
    back = VisualAutoencoder.load(enc.save(tmp_path / "enc.pt"))
    assert all(torch.equal(x, y) for x, y in zip(back.state_dict().values(), enc.state_dict().values(), strict=True))


# ----------------------------------------------------------------- shipped files against the manifest
@pytest.fixture
def defaults_copy(tmp_path):
    import shutil

    dst = tmp_path / "defaults"
    shutil.copytree(DEFAULTS_DIR, dst)
    return dst


def test_shipped_files_verify_against_the_manifest(defaults_copy):
    import json

    from dsafe_agents.shipped import verify_shipped

    names = list(json.loads((defaults_copy / "manifest.json").read_text())["files"])
    assert {"evaluator.pt", "copilot.pt", "bicycle.json"} <= set(names)
    for name in names:
        assert verify_shipped(defaults_copy / name) == defaults_copy / name
    assert verify_shipped(DEFAULTS_DIR / "copilot.pt") == DEFAULTS_DIR / "copilot.pt"  # the installed ones too


def test_a_corrupt_shipped_file_is_refused_with_both_digests(defaults_copy):
    import json

    from dsafe_agents.shipped import sha256, verify_shipped

    files = json.loads((defaults_copy / "manifest.json").read_text())["files"]
    expected = files["evaluator.pt"]["sha256"]
    p = defaults_copy / "evaluator.pt"
    verify_shipped(p)  # passes, and is remembered by path, size and modification time
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0x01  # one bit, same size
    p.write_bytes(bytes(raw))
    os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 1_000_000))
    with pytest.raises(ValueError, match=rf"evaluator\.pt: the shipped file does not match .*manifest\.json: "
                                         rf"sha256 expected {expected}, got {sha256(p)}"):
        verify_shipped(p)
    (defaults_copy / "bicycle.json").write_text("{}")
    with pytest.raises(ValueError, match=rf"bicycle\.json: .*sha256 expected .* got .*2 bytes, the manifest says "
                                         rf"{files['bicycle.json']['bytes']}"):
        verify_shipped(defaults_copy / "bicycle.json")


def test_shipped_check_needs_a_manifest_that_lists_the_file(defaults_copy):
    from dsafe_agents.shipped import verify_shipped

    (defaults_copy / "extra.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match=r"extra\.pt: not listed with a sha256 in .*manifest\.json"):
        verify_shipped(defaults_copy / "extra.pt")
    with pytest.raises(FileNotFoundError, match="shipped file not found"):
        verify_shipped(defaults_copy / "absent.pt")
    (defaults_copy / "manifest.json").unlink()
    with pytest.raises(ValueError, match=r"copilot\.pt: cannot check the shipped file, no readable manifest"):
        verify_shipped(defaults_copy / "copilot.pt")
