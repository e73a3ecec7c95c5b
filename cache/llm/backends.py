"""LLM backends behind one interface, and the registry that builds them by name.

Owns the ``LLMBackend`` protocol, the ``@backend(name)`` factory registry (``create_backend``),
and two backends:

- ``openai``: any OpenAI-compatible ``/v1/chat/completions`` endpoint (OpenAI, vLLM, Ollama,
  llama.cpp server) through the official ``openai`` client, with our own retries and backoff;
- ``hf``: a local ``transformers`` causal LM loaded from a directory (optionally a GGUF file),
  which also answers choice-constrained requests by log-likelihood.

The deterministic ``mock`` backend lives in ``cache/llm/mock.py`` and is imported the first
time it is asked for. Backends never cache; ``cache.llm.cache.CachedLLM`` does.
"""

from __future__ import annotations

import base64
import email.utils
import json
import os
import time
import urllib.parse
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

from cache.llm.errors import LLMBackendError, LLMRefusalError, UnknownBackendError
from cache.llm.pricing import cost_usd
from cache.llm.types import ImagePart, LLMRequest, LLMResponse, Message, TextPart
from harness.core.registry import Registry

# --------------------------------------------------------------------------- protocol/registry


@runtime_checkable
class LLMBackend(Protocol):
    """What every backend provides.

    Attributes:
        name: the registered backend name; goes into every request (and so the cache key).
        model: the model id this backend answers with.

    A backend may also have an ``endpoint`` attribute (a string): which server or model file
    answers, beside the model id; it goes into every request too (see
    ``LLMRequest.endpoint``). Without one the endpoint is ``""`` (``backend_endpoint``).
    """

    name: str
    model: str

    def complete(self, request: LLMRequest) -> LLMResponse:
        """Answer one request (``response.cache`` is ``"off"``: backends do not cache).

        A request with ``choices`` must be answered with exactly one of them, or refused.
        """
        ...

    def describe(self) -> dict[str, Any]:
        """The factory options that rebuild this backend, for a run manifest (no secrets)."""
        ...


BackendFactory = Callable[..., LLMBackend]
_F = TypeVar("_F", bound=Callable[..., Any])

# Backends registered by modules outside cache/ are imported on first use (light imports).
BACKENDS: Registry[Any] = Registry("LLM backend", UnknownBackendError,
                                   lazy={"mock": "cache.llm.mock",
                                         "scripted": "cache.llm.mock"})


def backend(name: str) -> Callable[[_F], _F]:
    """Register a backend factory (a class or a function returning an ``LLMBackend``)."""
    return BACKENDS.register(name)


def backend_names() -> list[str]:
    """Names that ``create_backend`` accepts."""
    return BACKENDS.names()


def default_model(name: str) -> str | None:
    """The model backend ``name`` answers with when none is named (its factory's ``model``
    default, e.g. the mock's ``mock-llm-v1``), read without building it; None when the
    backend needs one named (hf: a model folder)."""
    import inspect

    param = inspect.signature(BACKENDS.get(name)).parameters.get("model")
    return param.default if param is not None and isinstance(param.default, str) else None


def create_backend(name: str, **options: Any) -> LLMBackend:
    """Build a registered backend by name with the factory's keyword options."""
    return BACKENDS.get(name)(**options)  # type: ignore[no-any-return]


def hf_model_spec(model: str | Path) -> tuple[Path, str | None]:
    """``--llm-model`` of the hf backend as (directory, GGUF file name or None): a model
    directory, or the path of a ``.gguf`` file inside one.

    Read from the name alone (a ``.gguf`` path that is not a directory is a GGUF file), never
    from what is on disk: a replay from the cache on a machine without the model files must
    compute the same endpoint, so the same cache keys, as the machine that ran the model.
    """
    p = Path(model)
    if p.suffix.lower() == ".gguf" and not p.is_dir():
        return p.parent, p.name
    return p, None


def hf_model_name(model: str | Path) -> str:
    """The hf backend's portable name for a ``--llm-model`` path (its endpoint, which is also
    its model id): what run ids and manifests record instead of a machine's path."""
    return hf_endpoint(*hf_model_spec(model))


def hf_endpoint(path: str | Path, gguf_file: str | None = None) -> str:
    """The hf backend's endpoint: the model directory's name (never an absolute path), plus
    ``/<gguf file>`` when one is given."""
    # resolve(): "." or "model/.." still name the directory they point at.
    dir_name = Path(path).resolve().name
    gguf_name = (Path(gguf_file).name if gguf_file and Path(gguf_file).is_absolute()
                 else gguf_file)
    return f"{dir_name}/{gguf_name}" if gguf_name else dir_name


def backend_endpoint(be: Any) -> str:
    """A backend's ``endpoint`` (``""`` for one that has none, like the mock)."""
    endpoint = getattr(be, "endpoint", "")
    return endpoint if isinstance(endpoint, str) else ""


def request_target(backend_name: str, model: str, endpoint: str) -> str:
    """``backend/model``, plus ``@endpoint`` when there is one (for error messages)."""
    return f"{backend_name}/{model}" + (f"@{endpoint}" if endpoint else "")


def _check_request(be: LLMBackend, request: LLMRequest) -> None:
    # The request's backend/model/endpoint are in the cache key; answering another model's
    # request would store an answer under a key that lies about who produced it.
    mine = (be.name, be.model, backend_endpoint(be))
    if (request.backend, request.model, request.endpoint) != mine:
        raise ValueError(f"request is for "
                         f"{request_target(request.backend, request.model, request.endpoint)}, "
                         f"backend is {request_target(*mine)}")


# --------------------------------------------------------------------------------- openai

#: Environment variables read by the ``openai`` backend.
BASE_URL_ENV = "HARNESS_LLM_BASE_URL"
MODEL_ENV = "HARNESS_LLM_MODEL"
API_KEY_ENV = "HARNESS_LLM_API_KEY"
API_KEY_FALLBACK_ENV = "OPENAI_API_KEY"
DEFAULT_BASE_URL = "https://api.openai.com/v1"

_RETRY_STATUSES = frozenset({408, 409, 429}) | frozenset(range(500, 600))
_CHAT_PATH = "/chat/completions"
# The openai client refuses to start without some credential; this placeholder is never sent
# (every request carries its own Authorization header, or explicitly none).
_NO_KEY = "harness-no-api-key"


class _Retryable(Exception):
    """A failed attempt worth retrying (never escapes ``OpenAIBackend._post``)."""

    def __init__(self, message: str, retry_after: float | None = None,
                 status: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after
        self.status = status


def _parse_retry_after(value: str | None) -> float | None:
    """Seconds to wait from a Retry-After header (delta-seconds or an HTTP date)."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _retry_after_of(headers: Mapping[str, str]) -> float | None:
    """Seconds a reply asks us to wait: ``retry-after-ms`` (OpenAI's, more precise) when
    present and valid, else ``Retry-After``."""
    ms = headers.get("retry-after-ms")
    if ms:
        try:
            return max(0.0, float(ms) / 1000.0)
        except ValueError:
            pass
    return _parse_retry_after(headers.get("retry-after"))


def _strip_userinfo(url: str) -> str:
    """The URL without ``user:password@`` (manifests and messages must not carry credentials)."""
    parts = urllib.parse.urlsplit(url)
    if "@" not in parts.netloc:
        return url
    netloc = parts.netloc.rsplit("@", 1)[1]
    return urllib.parse.urlunsplit(parts._replace(netloc=netloc))


def openai_endpoint(base_url: str) -> str:
    """The identity of an OpenAI-compatible server, as it goes into the cache key.

    The base URL without ``user:password@``, trailing slashes or a trailing
    ``/chat/completions``, with scheme and host lower-cased: ``http://u:p@Host:8000/v1/`` and
    ``http://host:8000/v1/chat/completions`` are both ``http://host:8000/v1``.
    """
    url = _strip_userinfo(base_url.strip()).rstrip("/")
    if url.endswith(_CHAT_PATH):
        url = url[:-len(_CHAT_PATH)].rstrip("/")
    parts = urllib.parse.urlsplit(url)
    return urllib.parse.urlunsplit(parts._replace(scheme=parts.scheme.lower(),
                                                  netloc=parts.netloc.lower()))


def _message_json(message: Message) -> dict[str, Any]:
    # Text-only messages go as a plain string: some servers (older llama.cpp, Ollama) reject
    # the list-of-parts form.
    if not message.images:
        return {"role": message.role, "content": message.text}
    parts: list[dict[str, Any]] = []
    for part in message.content:
        if isinstance(part, TextPart):
            parts.append({"type": "text", "text": part.text})
        else:
            assert isinstance(part, ImagePart)
            b64 = base64.b64encode(part.data).decode("ascii")
            parts.append({"type": "image_url",
                          "image_url": {"url": f"data:{part.mime_type};base64,{b64}"}})
    return {"role": message.role, "content": parts}


@backend("openai")
class OpenAIBackend:
    """An OpenAI-compatible chat-completions endpoint, through the official ``openai`` client.

    Retries are ours, not the client's: the client is built with ``max_retries=0`` and
    ``_post`` retries 408/409/429/5xx replies, timeouts and connection errors with doubling
    backoff, sleeping through the injected ``sleep``. The client's own retry loop sleeps with
    ``time.sleep`` plus random jitter and takes no sleeping function, so tests of it would
    really wait and could not check the delays; ours is exact (a ``Retry-After`` or
    ``retry-after-ms`` header replaces the computed backoff, capped at ``max_retry_after_s``)
    and costs no time in tests.

    The API key is read only from ``$HARNESS_LLM_API_KEY`` (else ``$OPENAI_API_KEY``) and sent
    as an explicit ``Authorization`` header on each request; with neither set the header is
    explicitly left out (local servers need none), so no other credential the client might
    find (``$OPENAI_ADMIN_KEY``, an Authorization line in ``$OPENAI_CUSTOM_HEADERS``) is ever
    sent. The key is never logged, stored, put in ``describe()``/``repr`` or left in an
    exception message. Credentials written into the URL (``user:password@``) are dropped
    before the client sees it (httpx would send them as Basic auth in place of the key) and
    never printed.

    Args:
        model: model id; default ``$HARNESS_LLM_MODEL``.
        base_url: endpoint root such as ``http://127.0.0.1:8000/v1`` (a trailing
            ``/chat/completions`` is accepted); default ``$HARNESS_LLM_BASE_URL``, else the
            OpenAI API.
        timeout_s: per-attempt timeout (connect, read, write and pool, each).
        max_retries: retries after the first attempt on 408/409/429/5xx, timeouts and
            connection errors.
        backoff_s: first backoff; doubles each retry, capped at ``max_backoff_s``.
        max_retry_after_s: cap on a server-requested wait.
        sleep: the sleeping function (tests pass a recorder).

    Attributes:
        endpoint: ``openai_endpoint(base_url)``, the server's identity in the cache key.
    """

    name = "openai"

    def __init__(self, model: str | None = None, base_url: str | None = None, *,
                 timeout_s: float = 60.0, max_retries: int = 5, backoff_s: float = 1.0,
                 max_backoff_s: float = 60.0, max_retry_after_s: float = 300.0,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        import openai  # here, not at module level: importing it takes about half a second

        model = model or os.environ.get(MODEL_ENV, "")
        if not model:
            raise ValueError(f"openai backend needs a model: pass model= or set ${MODEL_ENV}")
        self.model: str = model
        self.base_url: str = (base_url or os.environ.get(BASE_URL_ENV, "")
                              or DEFAULT_BASE_URL).rstrip("/")
        self.endpoint: str = openai_endpoint(self.base_url)
        self.timeout_s = float(timeout_s)
        self.max_retries = int(max_retries)
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.max_retry_after_s = float(max_retry_after_s)
        self._sleep = sleep
        self._api_key: str = (os.environ.get(API_KEY_ENV, "")
                              or os.environ.get(API_KEY_FALLBACK_ENV, ""))
        self._url_password: str = urllib.parse.urlsplit(self.base_url).password or ""
        # Any: the client's typed signatures differ across the supported major versions.
        self._auth: dict[str, Any] = {"Authorization": (f"Bearer {self._api_key}"
                                                        if self._api_key else openai.Omit())}
        self._client: Any = openai.OpenAI(api_key=self._api_key or _NO_KEY,
                                          base_url=self.endpoint, timeout=self.timeout_s,
                                          max_retries=0, default_headers=self._auth)

    def __repr__(self) -> str:
        return (f"OpenAIBackend(model={self.model!r}, base_url={self.endpoint!r},"
                f" api_key={'set' if self._api_key else 'unset'})")

    @property
    def url(self) -> str:
        """The chat-completions URL requests go to (no credentials)."""
        return self.endpoint + _CHAT_PATH

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model,
                "base_url": _strip_userinfo(self.base_url), "timeout_s": self.timeout_s,
                "max_retries": self.max_retries, "backoff_s": self.backoff_s}

    def _scrub(self, text: str) -> str:
        for secret in (self._api_key, self._url_password):
            if secret:
                text = text.replace(secret, "***")
        return text

    def body(self, request: LLMRequest) -> dict[str, Any]:
        """The JSON body sent for a request (the keyword arguments of ``create``)."""
        body: dict[str, Any] = {
            "model": request.model,
            "messages": [_message_json(m) for m in request.messages],
            "temperature": request.temperature,
            "max_tokens": request.max_tokens,
        }
        if request.stop:
            body["stop"] = list(request.stop)
        if request.seed is not None:
            body["seed"] = request.seed
        return body

    def _post_once(self, body: dict[str, Any]) -> dict[str, Any]:
        import openai

        try:
            # The raw response: we read the body ourselves, so a server that is only roughly
            # OpenAI-compatible still gets a precise error instead of a half-filled model.
            raw = self._client.chat.completions.with_raw_response.create(
                **body, extra_headers=self._auth)
            content: bytes = raw.http_response.content
        except openai.APIStatusError as exc:
            try:
                detail = exc.response.text
            except Exception:  # an unreadable error body still leaves the status
                detail = ""
            msg = f"HTTP {exc.status_code} from {self.url}: {detail.strip()[:500]}"
            if exc.status_code in _RETRY_STATUSES:
                raise _Retryable(msg, _retry_after_of(exc.response.headers),
                                 exc.status_code) from None
            raise LLMBackendError(self._scrub(msg), status=exc.status_code) from None
        except openai.APITimeoutError:
            raise _Retryable(f"no reply from {self.url} within {self.timeout_s:g} s "
                             f"(timeout)") from None
        except openai.APIConnectionError as exc:
            cause = exc.__cause__ or exc
            raise _Retryable(f"connection error to {self.url}: "
                             f"{type(cause).__name__}: {cause}") from None
        except openai.OpenAIError as exc:
            raise LLMBackendError(self._scrub(
                f"openai client error for {self.url}: {type(exc).__name__}: {exc}")) from None
        try:
            parsed = json.loads(content)
        except ValueError:
            raise LLMBackendError(self._scrub(
                f"non-JSON reply from {self.url}: {content[:200]!r}")) from None
        if not isinstance(parsed, dict):
            raise LLMBackendError(f"unexpected reply from {self.url}: not a JSON object")
        return parsed

    def _post(self, body: dict[str, Any]) -> dict[str, Any]:
        for attempt in range(self.max_retries + 1):
            try:
                return self._post_once(body)
            except _Retryable as exc:
                if attempt >= self.max_retries:
                    raise LLMBackendError(
                        self._scrub(f"{exc.message} (gave up after {attempt + 1} attempts)"),
                        retryable=True, status=exc.status) from None
                if exc.retry_after is not None:
                    delay = min(exc.retry_after, self.max_retry_after_s)
                else:
                    delay = min(self.max_backoff_s, self.backoff_s * (2 ** attempt))
                self._sleep(delay)
        raise AssertionError("unreachable")  # the loop always returns or raises

    def complete(self, request: LLMRequest) -> LLMResponse:
        _check_request(self, request)
        if request.choices:
            raise LLMBackendError(
                "choice-constrained mode (LLMRequest.choices) needs a local model that scores "
                "each choice's log-likelihood, such as the hf backend; the openai backend "
                "cannot score a given text")
        start = time.perf_counter()
        reply = self._post(self.body(request))
        latency = time.perf_counter() - start
        try:
            choice = reply["choices"][0]
            message = choice.get("message") or {}
            text = message.get("content")
            finish = choice.get("finish_reason")
        except (KeyError, IndexError, TypeError, AttributeError):
            raise LLMBackendError(self._scrub(
                f"reply without choices from {self.url}: {json.dumps(reply)[:300]}")) from None
        if finish == "content_filter" or message.get("refusal"):
            raise LLMRefusalError(self._scrub(
                f"model refused (finish_reason={finish!r}): {message.get('refusal') or ''}"))
        if not isinstance(text, str):
            raise LLMBackendError(f"reply has no text content (finish_reason={finish!r})")
        usage = reply.get("usage") or {}
        try:
            prompt_tokens = int(usage.get("prompt_tokens") or 0)
            completion_tokens = int(usage.get("completion_tokens") or 0)
        except (AttributeError, TypeError, ValueError):
            raise LLMBackendError(self._scrub(
                f"reply with malformed usage from {self.url}: {json.dumps(usage)[:200]}")) \
                from None
        return LLMResponse(text=text, prompt_tokens=prompt_tokens,
                           completion_tokens=completion_tokens, latency_s=latency,
                           created=time.time(),
                           cost_usd=cost_usd(self.name, self.model, prompt_tokens,
                                             completion_tokens),
                           cache="off")

# ------------------------------------------------------------------------------------- hf


def _truncate_at_stop(text: str, stop: tuple[str, ...]) -> str:
    """Cut the text before the first stop sequence (OpenAI semantics: stop not included)."""
    cut = len(text)
    for s in stop:
        if s:
            i = text.find(s)
            if i != -1:
                cut = min(cut, i)
    return text[:cut]


@backend("hf")
class HFBackend:
    """A local ``transformers`` causal LM, loaded by path.

    The tokenizer comes from the same path (and the same GGUF file when ``gguf_file`` is given).
    When the tokenizer has a chat template the messages are rendered through it; otherwise a
    single user message is used as the raw prompt and longer chats as ``role: text`` lines.
    Temperature 0 decodes greedily; otherwise samples with the request's seed, without
    disturbing the global torch RNG. Text only: a request with images is refused.

    A request with ``choices`` is answered as lm-evaluation-harness scores multiple choice:
    each choice's score is the summed log-likelihood of its tokens (tokenised on their own,
    without special tokens) right after the rendered prompt's tokens, and the answer is the
    best-scoring choice (ties: the first). The scores are in ``response.choice_scores``.
    Nothing is sampled, so temperature, seed, stop and max_tokens play no part. Write a
    choice as it would follow the prompt (with its leading space, if the prompt expects one).

    Args:
        path: directory with the model (``config.json`` + weights, or a GGUF file).
        gguf_file: GGUF file name inside ``path``.
        model: model id used in requests (and the cache key); default the directory name, plus
            ``/<gguf_file>`` when given.
        dtype: torch dtype name for the weights.
        device: torch device.
        require_files: refuse a ``path`` that is not a directory at once (False: only when a
            request must really be answered, as a replay from the cache never does).

    Attributes:
        endpoint: the model file's identity in the cache key: the directory's name, plus
            ``/<gguf_file>`` when given (never an absolute path, so caches are portable).
    """

    name = "hf"

    def __init__(self, path: str | Path, *, gguf_file: str | None = None,
                 model: str | None = None, dtype: str = "float32", device: str = "cpu",
                 require_files: bool = True) -> None:
        import torch

        self.path = Path(path)
        if require_files and not self.path.is_dir():
            from cache.llm.errors import ModelNotFoundError

            # Local folders only: a hub id fails here at once (no download retries), with
            # the way to get the folder.
            raise ModelNotFoundError(
                f"hf backend: model directory {self.path} does not exist; the hf backend loads "
                "a local folder: download the model where there is network (`huggingface-cli "
                f"download {self.path} --local-dir DIR`) and pass --llm-model DIR")
        self.gguf_file = gguf_file
        self.dtype = dtype
        self.device = device
        self.endpoint: str = hf_endpoint(self.path, gguf_file)
        self.model = model or self.endpoint
        torch_dtype = getattr(torch, dtype, None)
        if not isinstance(torch_dtype, torch.dtype):
            raise ValueError(f"hf backend: unknown dtype {dtype!r}")
        self._torch_dtype = torch_dtype
        # Loaded on first use, not here: a replay whose answers all come from the cache never
        # touches the model, so it needs neither the files nor the seconds loading takes.
        self._tok: Any = None
        self._model: Any = None

    def _load(self) -> None:
        from transformers import AutoModelForCausalLM, AutoTokenizer

        if not self.path.is_dir():
            raise LLMBackendError(f"hf backend: model directory {self.path} does not exist "
                                  f"(needed to answer a request for {self.model})")
        kwargs: dict[str, Any] = {"gguf_file": self.gguf_file} if self.gguf_file else {}
        # Any: transformers' own annotations do not describe these objects usefully.
        tok: Any = AutoTokenizer.from_pretrained(str(self.path), **kwargs)
        loader: Any = AutoModelForCausalLM
        lm: Any = loader.from_pretrained(str(self.path), dtype=self._torch_dtype, **kwargs)
        lm.to(self.device)
        lm.eval()
        self._tok, self._model = tok, lm

    @property
    def loaded(self) -> bool:
        """Whether the tokenizer and weights are in memory (they load on first use)."""
        return self._model is not None

    @property
    def _tokenizer(self) -> Any:
        if self._tok is None:
            self._load()
        return self._tok

    @_tokenizer.setter
    def _tokenizer(self, value: Any) -> None:
        self._tok = value

    @property
    def _lm(self) -> Any:
        if self._model is None:
            self._load()
        return self._model

    @_lm.setter
    def _lm(self, value: Any) -> None:
        self._model = value

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "path": str(self.path), "gguf_file": self.gguf_file,
                "model": self.model, "dtype": self.dtype, "device": self.device}

    @property
    def has_chat_template(self) -> bool:
        return bool(getattr(self._tokenizer, "chat_template", None))

    def render_prompt(self, messages: tuple[Message, ...]) -> str:
        """The exact text fed to the model for a chat."""
        for m in messages:
            if m.images:
                raise LLMBackendError("hf backend is text-only: the request contains an image")
        if self.has_chat_template:
            chat = [{"role": m.role, "content": m.text} for m in messages]
            rendered = self._tokenizer.apply_chat_template(chat, tokenize=False,
                                                           add_generation_prompt=True)
            return str(rendered)
        if len(messages) == 1 and messages[0].role == "user":
            return messages[0].text
        return "".join(f"{m.role}: {m.text}\n" for m in messages) + "assistant:"

    def prompt_ids(self, messages: tuple[Message, ...]) -> list[int]:
        """The token ids fed to the model for a chat (the rendered prompt, encoded)."""
        prompt = self.render_prompt(messages)
        # A chat template already inserts BOS and friends; adding them again shifts the prompt.
        enc = self._tokenizer(prompt, add_special_tokens=not self.has_chat_template)
        return [int(i) for i in enc["input_ids"]]

    def _choice_ids(self, choice: str) -> list[int]:
        ids = [int(i) for i in self._tokenizer(choice, add_special_tokens=False)["input_ids"]]
        if not ids:
            raise LLMBackendError(f"hf backend: choice {choice!r} encodes to no tokens")
        return ids

    def score_choices(self, messages: tuple[Message, ...], choices: Sequence[str]
                      ) -> tuple[float, ...]:
        """Summed log-likelihood of each choice's tokens after the prompt (see the class)."""
        return self._score(self._context_ids(messages), [self._choice_ids(c) for c in choices])

    def _context_ids(self, messages: tuple[Message, ...]) -> list[int]:
        ctx = self.prompt_ids(messages)
        if not ctx:  # the first choice token needs something to be predicted from
            bos = self._tokenizer.bos_token_id
            if bos is None:
                raise LLMBackendError("hf backend: the prompt encodes to no tokens and the "
                                      "tokenizer has no BOS token to score choices after")
            ctx = [int(bos)]
        return ctx

    def _score(self, ctx: list[int], conts: list[list[int]]) -> tuple[float, ...]:
        import copy
        import inspect

        import torch

        limit = getattr(self._lm.config, "max_position_embeddings", None)
        longest = len(ctx) + max(len(c) for c in conts)
        if isinstance(limit, int) and longest > limit:
            raise LLMBackendError(f"hf backend: prompt plus choice is {longest} tokens, over "
                                  f"the model's {limit}")
        # transformers 5 renamed ``past_key_values`` to ``cache`` (argument and output).
        cache_arg = ("cache" if "cache" in inspect.signature(self._lm.forward).parameters
                     else "past_key_values")
        scores: list[float] = []
        with torch.inference_mode():
            # The prompt runs once; each choice continues from a copy of its KV cache (a
            # forward pass extends the cache in place). Unpadded, so no mask can change a
            # score. A model that returns no cache gets one full pass per choice.
            out = self._lm(input_ids=torch.tensor([ctx], device=self.device), use_cache=True)
            past = out.get("cache")
            if past is None:
                past = out.get("past_key_values")
            first = torch.log_softmax(out.logits[0, -1].float(), dim=-1)
            for cont in conts:
                if past is None:
                    full = self._lm(input_ids=torch.tensor([ctx + cont], device=self.device))
                    rows = list(torch.log_softmax(full.logits[0, len(ctx) - 1:-1].float(),
                                                  dim=-1))
                else:
                    rows = [first]
                    if len(cont) > 1:
                        rest = self._lm(input_ids=torch.tensor([cont[:-1]], device=self.device),
                                        use_cache=True, **{cache_arg: copy.deepcopy(past)})
                        rows.extend(torch.log_softmax(rest.logits[0].float(), dim=-1))
                scores.append(sum(float(row[t].double()) for row, t in zip(rows, cont,
                                                                           strict=True)))
        return tuple(scores)

    def _complete_choice(self, request: LLMRequest) -> LLMResponse:
        ctx = self._context_ids(request.messages)
        conts = [self._choice_ids(c) for c in request.choices]
        start = time.perf_counter()
        scores = self._score(ctx, conts)
        latency = time.perf_counter() - start
        if request.choice_norm == "per_char":
            ranked = [sc / max(1, len(c)) for sc, c in zip(scores, request.choices, strict=True)]
        else:
            ranked = list(scores)
        best = max(range(len(ranked)), key=ranked.__getitem__)  # max keeps the first of ties
        return LLMResponse(text=request.choices[best], prompt_tokens=len(ctx),
                           completion_tokens=len(conts[best]), latency_s=latency,
                           created=time.time(), cost_usd=0.0, cache="off",
                           choice_scores=scores)

    def complete(self, request: LLMRequest) -> LLMResponse:
        import torch
        from transformers import GenerationConfig

        _check_request(self, request)
        if request.choices:
            return self._complete_choice(request)
        tok = self._tokenizer
        prompt = self.render_prompt(request.messages)
        # A chat template already inserts BOS and friends; adding them again shifts the prompt.
        enc = tok(prompt, return_tensors="pt", add_special_tokens=not self.has_chat_template)
        input_ids = enc["input_ids"].to(self.device)
        attention_mask = enc["attention_mask"].to(self.device)
        eos = self._lm.generation_config.eos_token_id
        if eos is None:
            eos = tok.eos_token_id
        pad = tok.pad_token_id
        if pad is None:
            pad = eos if isinstance(eos, int) else (eos[0] if eos else 0)
        sample = request.temperature > 0
        # A fresh config, so a checkpoint's own sampling defaults never change the answer.
        config = GenerationConfig(
            max_new_tokens=request.max_tokens, do_sample=sample,
            temperature=request.temperature if sample else None,
            top_k=0 if sample else None, top_p=1.0 if sample else None,
            eos_token_id=eos, pad_token_id=pad,
            stop_strings=list(request.stop) or None)
        start = time.perf_counter()
        with torch.random.fork_rng(devices=[]), torch.inference_mode():
            torch.manual_seed(request.seed if request.seed is not None else 0)
            out = self._lm.generate(input_ids=input_ids, attention_mask=attention_mask,
                                    generation_config=config,
                                    tokenizer=tok if request.stop else None)
        latency = time.perf_counter() - start
        new_ids = out[0, input_ids.shape[1]:]
        text = str(tok.decode(new_ids, skip_special_tokens=True))
        text = _truncate_at_stop(text, request.stop)
        return LLMResponse(text=text, prompt_tokens=int(input_ids.shape[1]),
                           completion_tokens=int(new_ids.shape[0]), latency_s=latency,
                           created=time.time(), cost_usd=0.0, cache="off")
