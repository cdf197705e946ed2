"""The GR00T N1.7 processor and Qwen3-VL backbone against upstream's, in CI: the fixture holds
what transformers' Qwen3VLProcessor and LeRobot 0.6.1's `Qwen3Backbone` (transformers 5.5.4,
the low end of our range) computed on the tiny checkpoint (tools/parity/
gr00t_backbone_parity.py); here our code runs on the installed transformers (the high end in
CI) on the same frames and text."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("cv2")

from transformers_low_end import needs_low_end, run_under_low_end

from univlat.config import BackboneConfig
from univlat.model.gr00t.images import ImageSettings
from univlat.model.gr00t.processor import Gr00tProcessor
from univlat.model.gr00t.tiny import TINY_RELEASE, make_tiny_gr00t, weights_checksum
from univlat.model.qwen3vl_backbone import Qwen3VLBackbone, build_qwen3vl

FIXTURE = Path(__file__).parent / "fixtures" / "gr00t_n17_backbone_reference.npz"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_gr00t(tmp_path_factory.mktemp("g") / "tiny")


@pytest.fixture(scope="module")
def reference():
    return np.load(FIXTURE)


def _backbone_weights(ckpt: Path) -> dict[str, torch.Tensor]:
    """The Qwen3-VL tensors of a GR00T checkpoint, named as transformers' model names them."""
    from univlat.model.checkpoint_io import read_weights

    prefix = "backbone.model."
    return {k.removeprefix(prefix): v.float() for k, v in read_weights(ckpt).items()
            if k.startswith(prefix)}


def _ours(tiny: Path, reference) -> tuple[dict, object]:
    kw = json.loads((tiny / "processor_config.json").read_text())["processor_kwargs"]
    proc = Gr00tProcessor.from_model_dir(tiny / "tiny-qwen3-vl",
                                         ImageSettings.from_processor_kwargs(kw))
    inputs = proc([str(s) for s in reference["instructions"]], reference["frames"])
    weights = _backbone_weights(tiny)
    assert weights_checksum(weights) == str(reference["weights_sha256"])
    model = build_qwen3vl(tiny / "tiny-qwen3-vl", TINY_RELEASE["select_layer"])
    model.load_state_dict(weights, strict=True)
    bb = Qwen3VLBackbone(BackboneConfig(kind="qwen3vl", model_name="tiny",
                                        select_layer=TINY_RELEASE["select_layer"]), model)
    return inputs, bb


def test_processor_outputs_match_upstream(tiny, reference):
    inputs, _ = _ours(tiny, reference)
    for key in ("input_ids", "attention_mask", "image_grid_thw"):
        np.testing.assert_array_equal(inputs[key].numpy(), reference[key], err_msg=key)
    np.testing.assert_array_equal(inputs["mm_token_type_ids"].numpy(),
                                  (reference["input_ids"] == 261).astype(np.int32))
    px = inputs["pixel_values"].numpy()
    np.testing.assert_allclose(px[:8], reference["pixel_head"], atol=1e-6)
    np.testing.assert_allclose(px.mean(1), reference["pixel_rows_mean"], atol=1e-6)
    np.testing.assert_allclose(px.std(1), reference["pixel_rows_std"], atol=1e-6)
    assert int(inputs["attention_mask"][1].sum()) < inputs["attention_mask"].shape[1]  # padded
    assert int(inputs["attention_mask"][1, 0]) == 0  # on the left


def test_backbone_features_match_upstream(tiny, reference):
    inputs, bb = _ours(tiny, reference)
    out = bb(inputs)
    np.testing.assert_allclose(out.features.numpy(), reference["features"], atol=1e-4, rtol=0)
    assert out.features.shape[-1] == 128 and out.image_mask.sum() == 4 * 64
    assert torch.equal(out.mask, inputs["attention_mask"] == 1)


def test_features_are_the_last_kept_layers_output_before_the_final_norm(tiny, reference):
    inputs, bb = _ours(tiny, reference)
    out = bb(inputs)
    normed = bb.model.model.language_model.norm(out.features)
    assert not torch.allclose(normed, out.features, atol=1e-3)  # the norm was not applied
    assert len(bb.model.model.language_model.layers) == TINY_RELEASE["select_layer"]


@needs_low_end
def test_the_low_end_of_the_transformers_range_gives_the_same_outputs(tmp_path):
    """The same tests, run under transformers 5.5.4 in a subprocess."""
    run_under_low_end(__file__, "match_upstream", tmp_path)
