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
from collections.abc import Sequence

import torch

from cerlla.domain.expression import extract_candidates
from cerlla.parser.llm import LanguageModel, LocalModel
from cerlla.parser.prompt import paper_messages, sentence_prompt
from cerlla.parser.store import ExampleStore

EXPRESSION_TOKENS = 32
"""The longest expression a parser writes, in tokens (a task of the domain needs two symbols, each maybe negated)."""


class InContextParser:
    def __init__(self, llm: LanguageModel, store: ExampleStore, constrained: bool = False):
        self.llm, self.store, self.constrained = llm, store, constrained

    def propose(self, instruction: str, n: int, temperature: float, greedy_first: bool = False) -> list[str]:
        """Candidates from one reply (the prompt asks for a list of 10); at T=0 the first only.
        Grammar-constrained, a reply is one expression, so there are ``n`` replies of at most
        :data:`EXPRESSION_TOKENS`.  With ``greedy_first``, the temperature-0 parse comes first
        (``""`` when there is none)."""
        messages = paper_messages(instruction, self.store.retrieve(instruction))
        if self.constrained:
            replies = self.llm.complete(messages, 1 if temperature <= 0 else n, temperature,
                                        max_new_tokens=EXPRESSION_TOKENS, constrained=True, greedy_first=greedy_first)
            return replies[:1] if temperature <= 0 else replies
        replies = self.llm.complete(messages, 1, temperature, max_new_tokens=160, greedy_first=greedy_first)
        first = (extract_candidates(replies[0])[:1] or [""]) if greedy_first else []
        candidates = extract_candidates(replies[-1])
        return first + (candidates[:1] if temperature <= 0 else candidates[:n])

    def samples(self, instruction: str, n: int, temperature: float, greedy_first: bool = False) -> list[str]:
        """The candidates as they come: one reply's list, or ``n`` replies when constrained."""
        return self.propose(instruction, n, temperature, greedy_first)

    def greedy(self, instructions: Sequence[str]) -> list[str]:
        """The temperature-0 parse of each instruction (the first candidate of the greedy reply)."""
        return [(self.propose(i, 1, 0.0) or [""])[0] for i in instructions]

    def likeliest(self, instruction: str, expressions: Sequence[str]) -> str:
        """The first of ``expressions``: a reply's text carries no likelihood to rank them by."""
        return expressions[0]


_TOP_LEVEL_OPERATOR = re.compile(r"[&|]")


def top_level_prefixes(expression: str) -> list[str]:
    """The prefixes of ``expression`` that end before a binary operator at depth 0, then itself."""
    out, depth = [], 0
    for i, ch in enumerate(expression):
        depth += (ch == "(") - (ch == ")")
        if depth == 0 and _TOP_LEVEL_OPERATOR.match(ch):
            out.append(expression[:i].strip())
    return out + [expression.strip()]


def _into_bf16(block, args, kwargs):
    """A frozen block's forward pre-hook: its floating-point inputs (hidden states, rotary tables,
    an additive attention mask) in bfloat16."""
    def cast(value):
        if isinstance(value, tuple):
            return tuple(cast(v) for v in value)
        return value.to(torch.bfloat16) if torch.is_tensor(value) and value.is_floating_point() else value
    return cast(args), {k: cast(v) for k, v in kwargs.items()}


def bf16_blocks(blocks) -> None:
    """Store transformer ``blocks`` in bfloat16 and run them so, each taking its inputs in bfloat16
    and giving its hidden states back in float32: a frozen trunk reads half the memory per token
    and multiplies in the CPU's bfloat16 instructions, wherever the model is run from (its own
    forward, :func:`run_blocks`, ``generate``)."""
    for block in blocks:
        if next(block.parameters()).dtype == torch.bfloat16:
            continue                                   # cast already (a second parser on the same model)
        block.to(torch.bfloat16)
        block.register_forward_pre_hook(_into_bf16, with_kwargs=True)
        block.register_forward_hook(lambda _block, _args, out: out.float())


def run_blocks(model, hidden: torch.Tensor, blocks) -> torch.Tensor:
    """``hidden`` ``(rows, tokens, width)``, right-padded, through transformer ``blocks`` of the
    base ``model`` (causal attention, positions from 0)."""
    positions = torch.arange(hidden.shape[1])[None]
    rope = model.rotary_emb(hidden, positions)
    for block in blocks:
        hidden = block(hidden, position_embeddings=rope, position_ids=positions)
    return hidden


class FinetunedParser:
    """The local model, fine-tuned (AdamW) on the store's verified pairs.

    Fine-tuning is incremental: each refresh takes ``steps`` gradient steps on
    batches of ``batch_size`` pairs drawn from the store, each batch holding
    the newest examples, so its cost does not grow with the store.

    With ``layers`` > 0 only the top ``layers`` transformer blocks learn.  The
    frozen blocks below them then map a pair's tokens to the same hidden states
    forever, so those states are computed once per pair and cached
    (:meth:`trunk_states`); each step runs just the trained blocks, and the
    vocabulary projection only at the expression's positions, the ones with a loss.

    With ``bf16`` the frozen blocks are stored and run in bfloat16 (:func:`bf16_blocks`) and the
    trained ones fine-tune under bfloat16 autocast (their weights and AdamW state float32);
    decoding and the reproduction checks run the trained blocks in float32.

    Args:
        llm: the local model (trained in place).
        layers: train only the top ``layers`` transformer blocks (0: every weight).
        lr: AdamW learning rate; ``constrained``: grammar-constrained sampling;
        ``prefixes``: add each sample's top-level prefixes to the beam; ``augment``: half of
        each batch comes from the store's :meth:`~ExampleStore.substitutions` (when it has any).
    """

    def __init__(self, llm: LocalModel, store: ExampleStore, lr: float = 3e-4, steps: int = 12,
                 batch_size: int = 8, constrained: bool = True, prefixes: bool = True, seed: int = 0,
                 layers: int = 0, augment: bool = False, bf16: bool = False):
        if not isinstance(llm, LocalModel):
            raise ValueError("the cerlla protocol fine-tunes the local model; use --protocol paper with openai:MODEL")
        self.llm, self.store = llm, store
        self.lr, self.steps, self.batch_size = lr, steps, batch_size
        self.constrained, self.prefixes, self.augment = constrained, prefixes, augment
        self._made: tuple[int, list[tuple[str, str]]] = (-1, [])
        self.generator = torch.Generator().manual_seed(seed)
        blocks = llm.model.model.layers
        self.frozen = len(blocks) - layers if layers else 0
        """Number of frozen blocks at the bottom (their output is cached per pair)."""
        self.bf16 = bf16
        if bf16:
            bf16_blocks(blocks[:self.frozen])
        trained = list(llm.model.parameters())
        if layers:
            for weight in trained:
                weight.requires_grad_(False)
            trained = [w for block in blocks[self.frozen:] for w in block.parameters()]
            for weight in trained:
                weight.requires_grad_(True)
        self.optimizer = torch.optim.AdamW(trained, lr=lr, weight_decay=0.0)
        self._trunk: dict[tuple[str, str], torch.Tensor] = {}
        self.vocabulary = llm.grammar_vocabulary() if constrained else None
        """``(k,)`` token ids the loss and the checks score (None: the whole vocabulary)."""
        self.vocabulary_index = torch.full((llm.model.config.vocab_size,), -1, dtype=torch.long)
        """Token id -> its position in :attr:`vocabulary` (-1: not in it)."""
        if self.vocabulary is not None:
            self.vocabulary_index[self.vocabulary] = torch.arange(len(self.vocabulary))

    def pair_tokens(self, pair: tuple[str, str]) -> tuple[list[int], list[int]]:
        """Token ids of prompt + expression + EOS, and labels (-100 on the prompt)."""
        tok = self.llm.tokenizer
        instruction, expression = pair
        prompt = tok(sentence_prompt(instruction)).input_ids
        target = tok(" " + expression).input_ids + [tok.eos_token_id]
        return prompt + target, [-100] * len(prompt) + target

    def padded_batch(self, pairs: Sequence[tuple[str, str]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(ids, attention mask, labels)``, each ``(len(pairs), width)``: :meth:`pair_tokens`
        right-padded with EOS (mask 0, label -100)."""
        rows = [self.pair_tokens(p) for p in pairs]
        width = max(len(ids) for ids, _ in rows)
        pad = self.llm.tokenizer.eos_token_id
        ids = torch.tensor([i + [pad] * (width - len(i)) for i, _ in rows])
        mask = torch.tensor([[1] * len(i) + [0] * (width - len(i)) for i, _ in rows])
        labels = torch.tensor([lab + [-100] * (width - len(lab)) for _, lab in rows])
        return ids, mask, labels

    @torch.no_grad()
    def trunk_states(self, pairs: Sequence[tuple[str, str]]) -> list[torch.Tensor]:
        """Each pair's hidden states entering the first trained block, ``(tokens, hidden)`` float32,
        cached: the pairs not met before go through the frozen blocks together, right-padded
        (attention is causal, so no real token sees the padding), and only through those blocks."""
        missing = list(dict.fromkeys(p for p in pairs if p not in self._trunk))
        if missing:
            model = self.llm.model.model
            ids, mask, _ = self.padded_batch(missing)
            hidden = run_blocks(model, model.embed_tokens(ids), model.layers[:self.frozen])
            for pair, states, tokens in zip(missing, hidden, mask.sum(dim=1).tolist()):
                self._trunk[pair] = states[:tokens].clone()
        return [self._trunk[p] for p in pairs]

    def target_logits(self, pairs: Sequence[tuple[str, str]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Teacher-forced next-token logits at the expression's positions: ``(logits (n, vocab),
        targets (n,), row (n,))``, ``n`` the expression and EOS tokens of all pairs.  When
        ``constrained``, ``vocab`` is the grammar's (:meth:`LocalModel.grammar_vocabulary`, 223
        tokens; ``targets`` index it), the only tokens constrained decoding can pick: the argmax
        and the sampling distribution over them are what decoding uses, and the projection costs
        a 220th of the full one.

        Rows are right-padded and attention is causal, so no real token ever sees padding.
        """
        model = self.llm.model.model
        ids, _, labels = self.padded_batch(pairs)
        if self.frozen:
            hidden = torch.nn.utils.rnn.pad_sequence(self.trunk_states(pairs), batch_first=True)
        else:
            hidden = model.embed_tokens(ids)
        hidden = run_blocks(model, hidden, model.layers[self.frozen:])
        targets = labels[:, 1:]
        scored = targets != -100                           # position t predicts token t + 1
        states = model.norm(hidden[:, :-1][scored])
        row = torch.arange(len(pairs))[:, None].expand_as(targets)[scored]
        return (*self.head(states, targets[scored]), row)

    def head(self, states: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The vocabulary projection of final-norm ``states`` ``(..., hidden)``: ``(logits (...,
        vocab), targets)``.  ``vocab`` is the grammar's (:attr:`vocabulary`) when constrained and
        every target token (``(...)`` ids) is in it, the targets then re-indexed into it; else the
        whole vocabulary, the targets as given."""
        head = self.llm.model.lm_head
        if self.vocabulary is not None and bool((self.vocabulary_index[targets] >= 0).all()):
            bias = None if head.bias is None else head.bias[self.vocabulary]
            return torch.nn.functional.linear(states, head.weight[self.vocabulary], bias), \
                self.vocabulary_index[targets]
        return head(states), targets

    def made_pairs(self) -> list[tuple[str, str]]:
        """The store's substitutions (``augment``), recomputed only when the store has changed."""
        if self._made[0] != self.store.version:
            self._made = (self.store.version, self.store.substitutions())
        return self._made[1]

    def fit(self, newest: Sequence[tuple[str, str]] = (), steps: int | None = None) -> float:
        """``steps`` gradient steps on the store (each batch leads with the ``newest`` pairs, at
        most half of it, and with ``augment`` half of the rest is made pairs); the mean loss
        (cross-entropy per expression token, nats)."""
        pairs = self.store.pairs()
        if not pairs:
            return float("nan")
        made = self.made_pairs() if self.augment else []
        self.llm.model.train()
        losses = []
        for _ in range(self.steps if steps is None else steps):
            pick = torch.randint(len(pairs), (self.batch_size,), generator=self.generator).tolist()
            batch = [pairs[i] for i in pick]
            if made:
                half = self.batch_size // 2
                pick = torch.randint(len(made), (half,), generator=self.generator).tolist()
                batch[-half:] = [made[i] for i in pick]
            lead = [newest[i] for i in torch.randperm(len(newest), generator=self.generator)[:self.batch_size // 2]]
            batch[:len(lead)] = lead
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                logits, targets, _ = self.target_logits(batch)
            loss = torch.nn.functional.cross_entropy(logits.float(), targets)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(loss.item())
        self.llm.model.eval()
        return sum(losses) / len(losses)

    def trained(self) -> list[torch.Tensor]:
        """The weights fine-tuning changes (the top ``layers`` blocks, or all): the optimizer's."""
        return [w for group in self.optimizer.param_groups for w in group["params"]]

    def trained_weights(self) -> list[torch.Tensor]:
        """A copy of :meth:`trained`."""
        return [w.detach().clone() for w in self.trained()]

    @torch.no_grad()
    def load_trained(self, weights: list[torch.Tensor]) -> None:
        """Put back weights from :meth:`trained_weights`."""
        for w, saved in zip(self.trained(), weights):
            w.copy_(saved)

    @torch.no_grad()
    def reproduced(self, pairs: Sequence[tuple[str, str]], batch_size: int = 32) -> list[bool]:
        """Would the greedy parse of each instruction be exactly its expression?  Checked in one
        teacher-forced pass: greedy decoding yields the expression if every expression token
        (and the EOS after it) is the argmax given the tokens before it (grammar-constrained
        decoding only removes tokens, so it then yields the expression too).  A little stricter
        than decoding, which could reach the same text by another tokenization."""
        out: list[bool] = []
        for start in range(0, len(pairs), batch_size):
            chunk = pairs[start:start + batch_size]
            logits, targets, row = self.target_logits(chunk)
            wrong = torch.zeros(len(chunk), dtype=torch.long).index_add_(0, row, (logits.argmax(-1) != targets).long())
            out += (wrong == 0).tolist()
        return out

    @torch.no_grad()
    def log_likelihoods(self, instruction: str, expressions: Sequence[str]) -> list[float]:
        """Each of ``expressions``' log-probability (nats: its tokens and the EOS after it) as the
        model's answer to ``instruction``, scored over :attr:`vocabulary` (what constrained
        decoding picks from) when constrained.  The prompt runs once; its key/value cache is
        shared by every expression (right-padded: attention is causal, so padding is never seen)."""
        from transformers import DynamicCache

        tok, model = self.llm.tokenizer, self.llm.model.model
        prompt = tok(sentence_prompt(instruction), return_tensors="pt").input_ids
        rows = [tok(" " + e).input_ids + [tok.eos_token_id] for e in expressions]
        width, n = max(map(len, rows)), len(rows)
        targets = torch.tensor([r + [tok.eos_token_id] * (width - len(r)) for r in rows])      # (n, width)
        real = torch.tensor([[t < len(r) for t in range(width)] for r in rows])
        cache = DynamicCache(config=self.llm.model.config)
        first = model(input_ids=prompt, cache=cache, use_cache=True).last_hidden_state[:, -1:]  # (1, 1, hidden)
        states = first.expand(n, -1, -1)
        if width > 1:
            cache.batch_repeat_interleave(n)
            positions = torch.arange(prompt.shape[1], prompt.shape[1] + width - 1).expand(n, -1)
            rest = model(input_ids=targets[:, :-1], cache=cache, use_cache=True, position_ids=positions)
            states = torch.cat([states, rest.last_hidden_state], dim=1)                     # (n, width, hidden)
        logits, targets = self.head(states, targets)
        scores = torch.log_softmax(logits, -1)
        picked = scores.gather(-1, targets[..., None])[..., 0]
        return (picked * real).sum(dim=1).tolist()

    def likeliest(self, instruction: str, expressions: Sequence[str]) -> str:
        """Of ``expressions``, the one the model itself would most likely write for ``instruction``
        (:meth:`log_likelihoods`)."""
        if len(expressions) == 1:
            return expressions[0]
        scores = self.log_likelihoods(instruction, expressions)
        return expressions[max(range(len(expressions)), key=scores.__getitem__)]

    def reproduces(self, pairs: Sequence[tuple[str, str]]) -> bool:
        """Does the greedy parse of every pair come back exactly (:meth:`reproduced`)?"""
        return all(self.reproduced(pairs))

    def greedy(self, instructions: Sequence[str]) -> list[str]:
        """The temperature-0 parse of each instruction, batched.  Where the store holds the
        instruction and the model reproduces its expression (:meth:`reproduced`, one
        teacher-forced pass), that is the parse; only the others are decoded."""
        stored = [(i, self.store.examples[i].expression) for i in dict.fromkeys(instructions) if i in self.store]
        known = {i: e for (i, e), ok in zip(stored, self.reproduced(stored)) if ok}
        rest = list(dict.fromkeys(i for i in instructions if i not in known))
        decoded = self.llm.greedy_batch([sentence_prompt(i) for i in rest], max_new_tokens=EXPRESSION_TOKENS,
                                        constrained=self.constrained) if rest else []
        known.update(zip(rest, decoded))
        return [known[i] for i in instructions]

    def samples(self, instruction: str, n: int, temperature: float, greedy_first: bool = False) -> list[str]:
        """The model's ``n`` answers as they come (repeats kept), after the greedy one when ``greedy_first``."""
        return self.llm.complete(sentence_prompt(instruction), n, temperature, max_new_tokens=EXPRESSION_TOKENS,
                                 constrained=self.constrained, greedy_first=greedy_first)

    def propose(self, instruction: str, n: int, temperature: float, greedy_first: bool = False) -> list[str]:
        """Distinct candidates from ``n`` samples (with their top-level prefixes when ``prefixes``);
        at T=0 the greedy parse only.  With ``greedy_first`` the greedy parse comes first (even
        when empty), drawn in the same decoding pass as the samples."""
        samples = self.samples(instruction, n, temperature, greedy_first)
        if temperature <= 0:
            return samples[:1]
        out = []
        for s in samples[greedy_first:]:
            out += top_level_prefixes(s) if self.prefixes else [s]
        return list(dict.fromkeys(samples[:greedy_first] + [c for c in out if c]))
