"""List prices of the models the paper used, and the cost of one answer.

Owns the price table (USD per 1M input / output tokens) and ``cost_usd``. Local backends (the
mock, ``hf``) cost 0; a remote model not in the table has an unknown cost (``None``, not 0), so a
run's total never silently under-reports. Prices are the providers' public list prices at the
time of writing; edit ``PRICES`` when they change (cached answers keep the cost they were
stored with).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ModelPrice:
    """Price of one model.

    Attributes:
        input_per_mtok: USD per 1,000,000 prompt tokens.
        output_per_mtok: USD per 1,000,000 completion tokens.
    """

    input_per_mtok: float
    output_per_mtok: float


PRICES: dict[str, ModelPrice] = {
    "gpt-3.5-turbo": ModelPrice(0.50, 1.50),
    "gpt-4o": ModelPrice(2.50, 10.00),
    "gpt-4o-mini": ModelPrice(0.15, 0.60),
}

#: Backends that run locally and never cost money.
FREE_BACKENDS: frozenset[str] = frozenset({"mock", "scripted", "hf"})


def price_of(model: str) -> ModelPrice | None:
    """Price of a model id; dated snapshots (``gpt-4o-2024-08-06``) use their family's price.

    The longest matching family wins, so ``gpt-4o-mini-...`` is priced as ``gpt-4o-mini``, not
    ``gpt-4o``.
    """
    name = model.strip().lower()
    if name in PRICES:
        return PRICES[name]
    family = [m for m in PRICES if name.startswith(m + "-")]
    if not family:
        return None
    return PRICES[max(family, key=len)]


def cost_usd(backend: str, model: str, prompt_tokens: int, completion_tokens: int
             ) -> float | None:
    """Cost of one answer in USD; 0 for local backends, ``None`` for an unpriced model."""
    if backend in FREE_BACKENDS:
        return 0.0
    price = price_of(model)
    if price is None:
        return None
    return (prompt_tokens * price.input_per_mtok
            + completion_tokens * price.output_per_mtok) / 1_000_000
