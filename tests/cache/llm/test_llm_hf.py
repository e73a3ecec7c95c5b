"""The ``hf`` backend on tiny random Llama / GPT-2 models with an in-process tokenizer, loaded
from disk: generation, choice-constrained scoring (against a brute-force argmax) and the
endpoint in the cache key."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

from cache.llm import (  # noqa: E402
    CachedLLM,
    HFBackend,
    ImagePart,
    LLMBackendError,
    LLMCallError,
    Message,
    create_backend,
    export_cache,
    import_cache,
    request_key,
)

CORPUS = [
    "go to the bedroom and turn on the lamp nearest the door",
    "walk into the kitchen and clean the sink next to the oven",
    "Thought: Action: action_maker Action Input: Final Answer: Not found! Found",
    "system user assistant : < > | / \" ' , . ! ?",
]
CHAT_TEMPLATE = ("{% for m in messages %}<|{{ m['role'] }}|> {{ m['content'] }} {% endfor %}"
                 "{% if add_generation_prompt %}<|assistant|>{% endif %}")


def _save_tiny_model(path: Path, chat_template: str | None, arch: str = "llama") -> Path:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import (
        GPT2Config,
        GPT2LMHeadModel,
        LlamaConfig,
        LlamaForCausalLM,
        PreTrainedTokenizerFast,
    )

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
    if arch == "gpt2":
        gpt2 = GPT2Config(vocab_size=len(fast), n_embd=32, n_layer=2, n_head=2, n_positions=256,
                          bos_token_id=fast.bos_token_id, eos_token_id=fast.eos_token_id)
        GPT2LMHeadModel(gpt2).save_pretrained(path)
    else:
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


@pytest.fixture(scope="module")
def gpt2_model(tmp_path_factory: pytest.TempPathFactory) -> HFBackend:
    return HFBackend(_save_tiny_model(tmp_path_factory.mktemp("tiny-gpt2"), None, "gpt2"))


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
    lazy = HFBackend(tmp_path, gguf_file="model.Q4_1.gguf")  # loads on first use, not here
    assert seen == []
    with pytest.raises(RuntimeError, match="stop here"):
        lazy.render_prompt((Message.user("x"),))
    assert seen == [{"path": str(tmp_path), "gguf_file": "model.Q4_1.gguf"}]
    with pytest.raises(FileNotFoundError):
        HFBackend(tmp_path / "absent")


# ------------------------------------------------------------------------- choice mode

CHOICE_CASES: list[tuple[tuple[Message, ...], tuple[str, ...]]] = [
    ((Message.user("Is the lamp in the bedroom? Final Answer:"),), (" Found", " Not found!")),
    ((Message.system("be brief"), Message.user("go to the kitchen")),
     ("with landmark", "without landmark")),
    ((Message.user("walk into the"),), ("kitchen", "bedroom", "bathroom", "sink next to the oven")),
    ((Message.user("Thought:"),), (" Action:", " Final Answer: Found", " Final Answer: Not found!",
                                    "!")),
]


def brute_force_scores(be: HFBackend, messages: tuple[Message, ...],
                       choices: tuple[str, ...]) -> list[float]:
    """Each choice's log-likelihood, one token at a time: a fresh forward pass on the prompt
    plus the choice's first j tokens predicts token j (no slicing shared with the backend)."""
    tok, lm = be._tokenizer, be._lm
    prompt = be.render_prompt(messages)
    ctx = tok(prompt, add_special_tokens=not be.has_chat_template)["input_ids"]
    scores = []
    for choice in choices:
        cont = tok(choice, add_special_tokens=False)["input_ids"]
        total = 0.0
        with torch.no_grad():
            for j, token in enumerate(cont):
                logits = lm(torch.tensor([ctx + cont[:j]])).logits[0, -1]
                total += float(torch.log_softmax(logits.double(), dim=-1)[token])
        scores.append(total)
    return scores


@pytest.mark.parametrize("which", ["chat_model", "plain_model", "gpt2_model"])
def test_choice_is_the_brute_force_argmax(which: str, request: pytest.FixtureRequest) -> None:
    be: HFBackend = request.getfixturevalue(which)
    llm = CachedLLM(be, mode="off")
    for messages, choices in CHOICE_CASES:
        resp = llm.chat(messages, choices=choices, temperature=1.0, max_tokens=1,
                        stop=["x"]).response
        expected = brute_force_scores(be, messages, choices)
        assert resp.choice_scores is not None and len(resp.choice_scores) == len(choices)
        assert resp.choice_scores == pytest.approx(expected, abs=1e-4)
        best = max(range(len(expected)), key=expected.__getitem__)
        assert resp.text == choices[best] and resp.text in choices
        assert resp.completion_tokens == len(be._tokenizer(choices[best],
                                                           add_special_tokens=False)["input_ids"])
        # Scores are log-probabilities of whole choices: negative, and choice order is kept.
        assert all(x < 0 for x in resp.choice_scores)
        reordered = llm.chat(messages, choices=tuple(reversed(choices))).response
        assert reordered.choice_scores == pytest.approx(tuple(reversed(resp.choice_scores)),
                                                        abs=1e-5)
        assert reordered.text == resp.text


def test_per_char_norm_picks_the_best_score_per_character(chat_model: HFBackend) -> None:
    llm = CachedLLM(chat_model, mode="off")
    differs = 0
    for messages, choices in CHOICE_CASES:
        resp = llm.chat(messages, choices=choices, choice_norm="per_char").response
        expected = brute_force_scores(chat_model, messages, choices)
        # Recorded scores stay the raw sums; the pick divides each by its length.
        assert resp.choice_scores == pytest.approx(expected, abs=1e-4)
        per_char = [x / len(c) for x, c in zip(expected, choices, strict=True)]
        assert resp.text == choices[max(range(len(per_char)), key=per_char.__getitem__)]
        differs += resp.text != choices[max(range(len(expected)), key=expected.__getitem__)]
    assert differs  # the cases include one where the two rules disagree
    with pytest.raises(ValueError, match="choice_norm must be one of"):
        llm.request(Message.user("q"), choices=("a",), choice_norm="mean")


def test_choice_scores_without_a_kv_cache_are_the_same(plain_model: HFBackend,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from transformers.modeling_outputs import CausalLMOutput

    lm = plain_model._lm

    class NoCache:
        """The model, answering without a KV cache (as some architectures do)."""

        config = lm.config

        def forward(self, input_ids: Any, use_cache: bool = False) -> Any:
            return CausalLMOutput(logits=lm(input_ids=input_ids, use_cache=False).logits)

        __call__ = forward

    messages, choices = CHOICE_CASES[2]
    cached = plain_model.score_choices(messages, choices)
    monkeypatch.setattr(plain_model, "_lm", NoCache())
    assert plain_model.score_choices(messages, choices) == pytest.approx(cached, abs=1e-4)
    assert cached == pytest.approx(brute_force_scores(plain_model, messages, choices), abs=1e-4)


def test_choice_answer_is_always_a_choice(plain_model: HFBackend) -> None:
    llm = CachedLLM(plain_model, mode="off")
    words = ["go", "to", "the", "bedroom", "kitchen", "lamp", "door", "Found", "sink", "oven"]
    seen: set[str] = set()
    for i in range(12):
        choices = tuple(dict.fromkeys(" ".join(words[(i + k) % len(words):][:1 + k % 3])
                                      for k in range(2 + i % 3)))
        text = llm.chat(Message.user(" ".join(words[:1 + i % 7])), choices=choices).response.text
        assert text in choices
        seen.add(text)
    assert len(seen) >= 2  # the scores decide, not the position


def test_choice_ties_go_to_the_first(plain_model: HFBackend,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(plain_model, "_score", lambda ctx, conts: (-2.0, -1.0, -1.0))
    resp = CachedLLM(plain_model, mode="off").chat(Message.user("go"),
                                                     choices=["a", "b", "c"]).response
    assert resp.text == "b" and resp.choice_scores == (-2.0, -1.0, -1.0)


def test_choice_scores_are_cached_and_exported(chat_model: HFBackend, tmp_path: Path) -> None:
    messages, choices = CHOICE_CASES[0]
    with CachedLLM(chat_model, tmp_path / "a") as llm:
        first = llm.chat(messages, choices=choices)
        hit = llm.chat(messages, choices=choices)
        free = llm.chat(messages, max_tokens=4)
    assert (first.event.cache, hit.event.cache, free.event.cache) == ("miss", "hit", "miss")
    assert hit.response.text == first.response.text
    assert hit.response.choice_scores == first.response.choice_scores is not None
    assert free.response.choice_scores is None and first.event.key != free.event.key
    export_cache(tmp_path / "e.parquet", tmp_path / "a")
    import_cache(tmp_path / "e.parquet", tmp_path / "b")
    with CachedLLM(chat_model, tmp_path / "b", "replay") as llm:
        assert llm.chat(messages, choices=choices).response.choice_scores == \
            first.response.choice_scores


def test_hf_endpoint_is_the_model_file_not_its_path(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    one = _save_tiny_model(tmp_path / "a" / "tiny", None)
    two = _save_tiny_model(tmp_path / "b" / "tiny-other", None)
    be1, be2 = HFBackend(one, model="tiny"), HFBackend(two, model="tiny")
    assert (be1.endpoint, be2.endpoint) == ("tiny", "tiny-other")
    monkeypatch.chdir(one)
    assert HFBackend(".").endpoint == "tiny"  # the directory's name, even when given as "."

    def key(be: HFBackend) -> str:
        return request_key(CachedLLM(be, mode="off").request(Message.user("hi")))

    assert key(be1) != key(be2)  # same model id, two model files: two keys
    assert key(be1) == key(HFBackend(one, model="tiny", device="cpu"))
    assert str(tmp_path) not in json_of(CachedLLM(be1, mode="off").request(Message.user("hi")))

    # A GGUF file: directory name plus file name (loading is faked; no GGUF needed).
    loaded_tok, loaded_lm = be1._tokenizer, be1._lm
    monkeypatch.setattr(transformers.AutoTokenizer, "from_pretrained",
                        classmethod(lambda cls, path, **kw: loaded_tok))
    monkeypatch.setattr(transformers.AutoModelForCausalLM, "from_pretrained",
                        classmethod(lambda cls, path, **kw: loaded_lm))
    gguf = HFBackend(one, gguf_file="model.Q4_1.gguf")
    assert gguf.endpoint == gguf.model == "tiny/model.Q4_1.gguf"
    assert gguf._lm is loaded_lm


def json_of(request: object) -> str:
    from cache.llm import canonical_json, request_payload

    return canonical_json(request_payload(request))  # type: ignore[arg-type]


def test_choice_errors(plain_model: HFBackend) -> None:
    llm = CachedLLM(plain_model, mode="off")
    with pytest.raises(LLMCallError, match="text-only"):
        llm.chat(Message.user("x", ImagePart(b"img")), choices=["a", "b"])
    with pytest.raises(ValueError, match="wraps hf/tiny-plain@"):
        llm.complete(llm.request(Message.user("x")).__class__(
            backend="hf", model="tiny-plain", messages=(Message.user("x"),),
            endpoint="elsewhere"))
