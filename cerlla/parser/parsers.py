"""Semantic parsers: instruction -> candidate expression strings.

- :class:`InContextParser` (the paper's protocol): Table 3's prompt with up
  to 10 BM25-retrieved verified examples; one reply, split into candidates.
- :class:`FinetunedParser` (the ``cerlla`` protocol, local model only): the
  model is fine-tuned on the verified examples as they come in, prompted with
  ``Sentence: ...\\nExpression:``, and sampled with grammar-constrained decoding,
  so every candidate is a valid expression.  Each sample also yields its
  top-level prefixes ("A & B & C" gives "A" and "A & B"): short hypotheses
  from the model's own output, which the length rule favours anyway.
"""

from __future__ import annotations

import re
from typing import Sequence

import torch

from cerlla.domain.expression import extract_candidates
from cerlla.parser.llm import LanguageModel, LocalModel
from cerlla.parser.prompt import paper_messages, sentence_prompt
from cerlla.parser.store import ExampleStore


class InContextParser:
    def __init__(self, llm: LanguageModel, store: ExampleStore, constrained: bool = False):
        self.llm, self.store, self.constrained = llm, store, constrained

    def propose(self, instruction: str, n: int, temperature: float) -> list[str]:
        """Candidates from one reply (the prompt asks for a list of 10); at T=0 the first only."""
        messages = paper_messages(instruction, self.store.retrieve(instruction))
        reply = self.llm.complete(messages, 1, temperature, max_new_tokens=160, constrained=self.constrained)[0]
        candidates = extract_candidates(reply)
        return candidates[:1] if temperature <= 0 else candidates[:n]

    def greedy(self, instructions: Sequence[str]) -> list[str]:
        """The temperature-0 parse of each instruction (the first candidate of the greedy reply)."""
        return [(self.propose(i, 1, 0.0) or [""])[0] for i in instructions]


_TOP_LEVEL_OPERATOR = re.compile(r"[&|]")


def top_level_prefixes(expression: str) -> list[str]:
    """The prefixes of ``expression`` that end before a binary operator at depth 0, then itself."""
    out, depth = [], 0
    for i, ch in enumerate(expression):
        depth += (ch == "(") - (ch == ")")
        if depth == 0 and _TOP_LEVEL_OPERATOR.match(ch):
            out.append(expression[:i].strip())
    return out + [expression.strip()]


class FinetunedParser:
    """The local model, fine-tuned (all weights, AdamW) on the store's verified pairs.

    Fine-tuning is incremental: each refresh takes ``steps`` gradient steps on
    batches of ``batch_size`` pairs drawn from the store, each batch holding
    the newest example, so its cost does not grow with the store.

    Args:
        llm: the local model (trained in place).
        layers: train only the top ``layers`` transformer blocks (0: every weight);
            the backward pass then stops there, which makes each step far cheaper.
        lr: AdamW learning rate; ``constrained``: grammar-constrained sampling;
        ``prefixes``: add each sample's top-level prefixes to the beam.
    """

    def __init__(self, llm: LocalModel, store: ExampleStore, lr: float = 3e-4, steps: int = 12,
                 batch_size: int = 8, constrained: bool = True, prefixes: bool = True, seed: int = 0,
                 layers: int = 0):
        if not isinstance(llm, LocalModel):
            raise ValueError("the cerlla protocol fine-tunes the local model; use --protocol paper with openai:MODEL")
        self.llm, self.store = llm, store
        self.lr, self.steps, self.batch_size = lr, steps, batch_size
        self.constrained, self.prefixes = constrained, prefixes
        self.generator = torch.Generator().manual_seed(seed)
        trained = list(llm.model.parameters())
        if layers:
            for weight in trained:
                weight.requires_grad_(False)
            trained = [w for block in llm.model.model.layers[-layers:] for w in block.parameters()]
            for weight in trained:
                weight.requires_grad_(True)
        self.optimizer = torch.optim.AdamW(trained, lr=lr, weight_decay=0.0)

    def training_batch(self, pairs: Sequence[tuple[str, str]]) -> tuple[torch.Tensor, ...]:
        """Token ids, attention mask and labels (-100 outside the expression and EOS)."""
        tok = self.llm.tokenizer
        rows = []
        for instruction, expression in pairs:
            prompt = tok(sentence_prompt(instruction)).input_ids
            target = tok(" " + expression).input_ids + [tok.eos_token_id]
            rows.append((prompt + target, [-100] * len(prompt) + target))
        width = max(len(ids) for ids, _ in rows)
        pad = tok.eos_token_id
        ids = torch.tensor([r[0] + [pad] * (width - len(r[0])) for r in rows])
        labels = torch.tensor([r[1] + [-100] * (width - len(r[1])) for r in rows])
        mask = torch.tensor([[1] * len(r[0]) + [0] * (width - len(r[0])) for r in rows])
        return ids, mask, labels

    def fit(self, newest: tuple[str, str] | None = None, steps: int | None = None) -> float:
        """``steps`` gradient steps on the store (each batch holds ``newest``); the mean loss."""
        pairs = self.store.pairs()
        if not pairs:
            return float("nan")
        model = self.llm.model
        model.train()
        losses = []
        for _ in range(self.steps if steps is None else steps):
            pick = torch.randint(len(pairs), (self.batch_size,), generator=self.generator).tolist()
            batch = [pairs[i] for i in pick]
            if newest is not None:
                batch[0] = newest
            ids, mask, labels = self.training_batch(batch)
            loss = model(input_ids=ids, attention_mask=mask, labels=labels).loss
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(loss.item())
        model.eval()
        return sum(losses) / len(losses)

    def greedy(self, instructions: Sequence[str]) -> list[str]:
        """The temperature-0 parse of each instruction, batched."""
        return self.llm.greedy_batch([sentence_prompt(i) for i in instructions], max_new_tokens=32,
                                     constrained=self.constrained)

    def propose(self, instruction: str, n: int, temperature: float) -> list[str]:
        samples = self.llm.complete(sentence_prompt(instruction), n, temperature, max_new_tokens=32,
                                    constrained=self.constrained)
        if temperature <= 0:
            return samples[:1]
        out = []
        for s in samples:
            out += top_level_prefixes(s) if self.prefixes else [s]
        return list(dict.fromkeys(c for c in out if c))
