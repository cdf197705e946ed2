"""Our pi0.5 against LeRobot 0.6.1's PI05Policy, in CI: the fixture holds what LeRobot computed
(tools/parity/pi05_parity.py, transformers 5.5.4) on the tiny LeRobot-layout checkpoint from
the same seed; here our code recomputes it from the same raw inputs, on the installed
transformers and (in a subprocess) on the low end of the range."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from transformers_low_end import needs_low_end, run_under_low_end

from univlat.model.pi05.checkpoint import file_name, load_pi05
from univlat.model.pi05.paligemma import vision_prefix
from univlat.model.pi05.tiny import make_tiny_pi05

FIXTURE = Path(__file__).parent / "fixtures" / "pi05_reference.npz"


@pytest.fixture(scope="module")
def reference():
    return np.load(FIXTURE)


@pytest.fixture(scope="module")
def ours(tmp_path_factory, reference):
    ckpt = make_tiny_pi05(tmp_path_factory.mktemp("p") / "tiny", "lerobot",
                          seed=int(reference["weights_seed"]), dtype=torch.float32)
    policy, _, _ = load_pi05(ckpt, "no_tactile", overrides={"pi05.empty_cameras": 1})
    return policy


def _batch(reference) -> dict:
    return {"instruction": [str(s) for s in reference["instruction"]],
            "state": torch.from_numpy(reference["state"]),
            "images": torch.from_numpy(reference["images"])}


def test_prompt_and_images_match_upstream(ours, reference):
    b = _batch(reference)
    proc = ours.backbone.processor(b["instruction"], b["state"], b["images"])
    np.testing.assert_array_equal(proc["input_ids"].numpy(), reference["input_ids"])
    np.testing.assert_array_equal(proc["attention_mask"].numpy(),
                                  reference["attention_mask"].astype(bool))
    np.testing.assert_allclose(proc["pixel_values"].numpy(), reference["pixel_values"],
                               atol=1e-6)
    assert proc["image_slots"].tolist() == [[True, True, False]] * 2  # the empty camera


def test_chunk_matches_upstream(ours, reference):
    chunk = ours.eval().predict_chunk(_batch(reference),
                                      noise=torch.from_numpy(reference["noise"]))
    assert chunk.shape == (2, 50, 32)
    err = float(np.abs(chunk.numpy() - reference["chunk"]).max())
    assert err < 1e-4, err


def test_training_loss_and_gradients_match_upstream(ours, reference):
    ours.train().zero_grad(set_to_none=True)
    out = ours({**_batch(reference), "action": torch.from_numpy(reference["action"])},
               noise=torch.from_numpy(reference["noise"]),
               time=torch.from_numpy(reference["time"]))
    assert abs(float(out["loss_action"].detach()) - float(reference["loss"])) < 1e-5
    out["loss_action"].backward()
    vision = vision_prefix(ours.backbone.paligemma)
    grads = {file_name(n, vision): p.grad for n, p in ours.named_parameters()
             if p.grad is not None}
    assert sorted(grads) == sorted(str(n) for n in reference["grad_names"])
    norms = np.array([float(grads[str(n)].norm()) for n in reference["grad_names"]])
    np.testing.assert_allclose(norms, reference["grad_norms"], rtol=1e-4, atol=1e-9)
    assert not any(p.grad is not None for p in ours.backbone.parameters())  # VLM frozen


@needs_low_end
def test_the_low_end_of_the_transformers_range_gives_the_same_outputs(tmp_path):
    run_under_low_end(__file__, "match_upstream", tmp_path)
