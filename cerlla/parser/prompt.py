"""The paper's prompt (Table 3) and the fine-tuned parser's plain format."""

from __future__ import annotations

from collections.abc import Sequence

from cerlla.parser.llm import Messages

SYSTEM_PROMPT = (
    "We are going to map sentences to Boolean expressions. The Boolean expression variable Symbols are "
    "numbered 0 to 8, e.g. Symbol_0, Symbol_1... The operators are and : &, or : |, not : ~. I will now give "
    "a new sentence and you will come up with an expression. Now wait for a new sentence command. Respond "
    "with a list of 10 candidate Boolean expressions. Respond only with the list of Boolean expressions. "
    "Never say anything else."
)
"""Table 3's system text, verbatim."""
MAX_EXAMPLES = 10


def paper_messages(command: str, examples: Sequence[tuple[str, str]]) -> Messages:
    """Table 3: the system text, up to 10 ``(instruction, expression)`` examples as
    user/assistant turns (most relevant last, nearest the command), then the command."""
    messages = [{"role": "system", "content": SYSTEM_PROMPT}]
    for instruction, expression in list(examples)[:MAX_EXAMPLES][::-1]:
        messages += [{"role": "user", "content": instruction}, {"role": "assistant", "content": expression}]
    messages.append({"role": "user", "content": command})
    return messages


def sentence_prompt(instruction: str) -> str:
    """The fine-tuned parser's prompt; the model continues it with `` EXPRESSION<eos>``."""
    return f"Sentence: {instruction}\nExpression:"
