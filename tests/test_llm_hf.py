"""The ``hf`` backend on a tiny random Llama with an in-process tokenizer, loaded from disk."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

from cache.llm import CachedLLM, HFBackend, ImagePart, LLMBackendError, Message, create_backend  # noqa: E402

CORPUS = [
    "go to the bedroom and turn on the lamp nearest the door",
    "walk into the kitchen and clean the sink next to the oven",
    "Thought: Action: action_maker Action Input: Final Answer: Not found! Found",
    "system user assistant : < > | / \" ' , . ! ?",
]
CHAT_TEMPLATE = ("{% for m in messages %}<|{{ m['role'] }}|> {{ m['content'] }} {% endfor %}"
                 "{% if add_generation_prompt %}<|assistant|>{% endif %}")


def _save_tiny_model(path: Path, chat_template: str | None) -> Path:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=["<unk>", "<s>", "</s>"],
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(CORPUS, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", bos_token="<s>",
                                   eos_token="</s>")
    if chat_template:
        fast.chat_template = chat_template
    torch.manual_seed(0)
    config = LlamaConfig(vocab_size=len(fast), hidden_size=32, intermediate_size=64,
                         num_hidden_layers=2, num_attention_heads=2, num_key_value_heads=2,
                         max_position_embeddings=256, bos_token_id=fast.bos_token_id,
                         eos_token_id=fast.eos_token_id, pad_token_id=None)
    LlamaForCausalLM(config).save_pretrained(path)
    fast.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def chat_model(tmp_path_factory: pytest.TempPathFactory) -> HFBackend:
    path = _save_tiny_model(tmp_path_factory.mktemp("tiny-llama-chat"), CHAT_TEMPLATE)
    be = create_backend("hf", path=path)
    assert isinstance(be, HFBackend)
    return be


@pytest.fixture(scope="module")
def plain_model(tmp_path_factory: pytest.TempPathFactory) -> HFBackend:
    return HFBackend(_save_tiny_model(tmp_path_factory.mktemp("tiny-llama-plain"), None),
                     model="tiny-plain")


def test_chat_template_is_used(chat_model: HFBackend) -> None:
    msgs = (Message.system("be brief"), Message.user("go to the kitchen"))
    assert chat_model.has_chat_template
    assert chat_model.render_prompt(msgs) == ("<|system|> be brief <|user|> go to the kitchen "
                                              "<|assistant|>")
    assert chat_model.model == chat_model.path.name


def test_plain_prompt_without_template(plain_model: HFBackend) -> None:
    assert not plain_model.has_chat_template
    assert plain_model.render_prompt((Message.user("go to the kitchen"),)) == "go to the kitchen"
    assert plain_model.render_prompt((Message.system("s"), Message.user("u"))) == \
        "system: s\nuser: u\nassistant:"


def test_greedy_is_deterministic_and_counts_tokens(chat_model: HFBackend,
                                                   tmp_path: Path) -> None:
    with CachedLLM(chat_model, tmp_path) as llm:
        first = llm.chat(Message.user("go to the bedroom"), max_tokens=8)
        second = CachedLLM(chat_model, mode="off").chat(Message.user("go to the bedroom"),
                                                         max_tokens=8)
        hit = llm.chat(Message.user("go to the bedroom"), max_tokens=8)
    assert first.response.text == second.response.text == hit.response.text
    assert (first.event.cache, second.event.cache, hit.event.cache) == ("miss", "off", "hit")
    prompt = chat_model.render_prompt((Message.user("go to the bedroom"),))
    n_prompt = len(chat_model._tokenizer(prompt, add_special_tokens=False)["input_ids"])
    assert first.response.prompt_tokens == n_prompt
    assert 1 <= first.response.completion_tokens <= 8
    assert first.response.cost_usd == 0.0


def test_sampling_follows_the_seed_and_leaves_global_rng(plain_model: HFBackend) -> None:
    llm = CachedLLM(plain_model, mode="off")
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)

    def sample(seed: int) -> str:
        return llm.chat(Message.user("walk into the"), temperature=1.0, max_tokens=12,
                        seed=seed).response.text

    texts = [sample(s) for s in range(4)]
    assert torch.rand(1) == expected_next  # generation used its own RNG state
    assert sample(2) == texts[2]
    assert len(set(texts)) >= 2


def test_stop_sequence_cuts_the_answer(plain_model: HFBackend) -> None:
    llm = CachedLLM(plain_model, mode="off")
    full = llm.chat(Message.user("go to"), max_tokens=20).response.text
    assert len(full) > 4
    stop = full[2:4]
    cut = llm.chat(Message.user("go to"), max_tokens=20, stop=[stop]).response.text
    assert cut == full[:full.index(stop)]


def test_images_refused_and_gguf_option_passed(plain_model: HFBackend,
                                               monkeypatch: pytest.MonkeyPatch,
                                               tmp_path: Path) -> None:
    with pytest.raises(LLMBackendError, match="text-only"):
        plain_model.render_prompt((Message.user("x", ImagePart(b"img")),))
    seen: list[dict[str, Any]] = []

    def fake(cls: Any, path: str, **kwargs: Any) -> Any:
        seen.append({"path": path, **kwargs})
        raise RuntimeError("stop here")

    monkeypatch.setattr(transformers.AutoTokenizer, "from_pretrained", classmethod(fake))
    with pytest.raises(RuntimeError, match="stop here"):
        HFBackend(tmp_path, gguf_file="model.Q4_1.gguf")
    assert seen == [{"path": str(tmp_path), "gguf_file": "model.Q4_1.gguf"}]
    with pytest.raises(FileNotFoundError):
        HFBackend(tmp_path / "absent")
