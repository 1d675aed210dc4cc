"""Text encoders: MiniLM token embeddings offline, T5 from a local directory (and its one-line errors)."""

import pytest
import torch

from cogrobot.core.errors import ConfigError
from cogrobot.registry import get_registry


@pytest.fixture(scope="module")
def minilm():
    return get_registry().build("text_encoder", "minilm", {"max_tokens": 16})


def test_minilm_tokens_mask_and_padding(minilm):
    tok, mask = minilm.encode(["lift the pot with both arms", "open"])
    assert tok.shape == (2, 16, 384) and minilm.dim == 384
    n = minilm.tokenizer(["lift the pot with both arms", "open"])["input_ids"]
    assert mask.sum(1).tolist() == [len(n[0]), len(n[1])]  # [CLS] ... [SEP], no more
    assert tok[1, mask[1].sum() :].abs().max() == 0  # padding positions carry nothing
    assert tok[0, : mask[0].sum()].norm(dim=-1).min() > 0.1


def test_minilm_is_semantic(minilm):
    tok, mask = minilm.encode(["lift the pot", "raise the pot", "the weather is sunny today"])
    pooled = torch.nn.functional.normalize((tok * mask[..., None]).sum(1) / mask.sum(1, keepdim=True), dim=-1)
    sim = pooled @ pooled.T
    assert sim[0, 1] > sim[0, 2] + 0.1, sim


def test_cache_encodes_each_instruction_once(monkeypatch):
    enc = get_registry().build("text_encoder", "minilm", {"max_tokens": 8})
    calls = []
    real = enc._encode
    monkeypatch.setattr(enc, "_encode", lambda texts: calls.append(list(texts)) or real(texts))
    a, _ = enc.encode(["lift", "hand over", "lift"])
    b, _ = enc.encode(["hand over", "lift"])
    assert calls == [["lift", "hand over"]]
    assert torch.equal(a[0], b[1]) and torch.equal(a[1], b[0])


def test_t5_without_model_dir_is_one_line_config_error():
    with pytest.raises(ConfigError) as err:
        get_registry().build("text_encoder", "t5", {})
    msg = str(err.value)
    assert "model_dir" in msg and "\n" not in msg


def test_t5_missing_dir_names_the_path(tmp_path):
    with pytest.raises(ConfigError, match=str(tmp_path / "nope")):
        get_registry().build("text_encoder", "t5", {"model_dir": str(tmp_path / "nope")})


def test_t5_loads_a_local_cogvideox_layout(tmp_path, tiny):
    t5 = tiny.build("text_encoder", "t5")  # tiny and random
    t5.model.save_pretrained(tmp_path / "text_encoder")
    t5.tokenizer.save_pretrained(tmp_path / "tokenizer")
    loaded = get_registry().build("text_encoder", "t5", {"model_dir": str(tmp_path), "max_tokens": t5.max_tokens})
    texts = ["lift the pot", "hand the block over"]
    a, ma = t5.encode(texts)
    b, mb = loaded.encode(texts)
    assert loaded.dim == t5.dim == 32 and torch.equal(ma, mb)
    torch.testing.assert_close(a, b)
