"""``fnav-train tokenizer``: a word vocabulary for tiny models, made from datasets' instructions."""

from __future__ import annotations

import argparse
from pathlib import Path

from fnav_train.commands.common import add_command, say


TOKENIZER_HELP = """\
Write a word-level tokenizer.json for a model trained from scratch (model.kind: tiny): the words of
the prompt (system prompt, user template, chat roles), the action names and every word of the
instructions of DATASET..., each word one token, other words one unknown token; the chat
template's special tokens kept, so the loader and the agent drive it as they drive Qwen's. The
tiny model takes its vocabulary size and special-token ids from it. Then the unknown-token rate
of each dataset's instructions is printed (0% for the datasets it was made from).

A tiny run with data.tokenizer: tiny makes such a file from its own datasets when it starts
(RUN/tokenizer.json); this command makes one to share between runs (e.g. over the training and
the evaluation sets, so both read every word), given as data.tokenizer: FILE."""


TOKENIZER_EXAMPLES = """\
example:
  fnav-train tokenizer datasets/world-train datasets/world-val --out runs/world-tokenizer.json
  fnav-train train --config src-train/configs/world-cpu.yaml --out runs/world \\
      --set 'data.datasets=[datasets/world-train]' --set data.tokenizer=runs/world-tokenizer.json
"""


def add_tokenizer_command(subcommands) -> None:
    parser = add_command(subcommands, "tokenizer", "write a word-level tokenizer covering datasets (tiny runs)",
                          TOKENIZER_HELP, TOKENIZER_EXAMPLES)
    parser.add_argument("datasets", nargs="+", metavar="DATASET", help="datasets made by fnav-data build-shards")
    parser.add_argument("--out", required=True, metavar="FILE", help="the tokenizer.json to write")
    parser.add_argument("--no-system-prompt", action="store_true",
                        help="leave the released system prompt's words out (for runs with data.system_prompt: null)")
    parser.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    parser.set_defaults(handler=run_tokenizer)


def run_tokenizer(args: argparse.Namespace) -> int:
    import fnav_data

    from fnav_train.atomic import write_text
    from fnav_train.run.model import RunError
    from fnav_train.model.word_tokenizer import build_word_tokenizer, dataset_instructions, unknown_token_rate

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise RunError(f"{out} exists (pass --overwrite to replace it)")
    texts = {}
    for directory in args.datasets:
        try:
            texts[directory] = dataset_instructions(directory)
        except fnav_data.FnavError as e:
            raise RunError(f"{directory}: {e}") from None
    options = {"system_prompt": None} if args.no_system_prompt else {}
    tokenizer = build_word_tokenizer([text for group in texts.values() for text in group], **options)
    write_text(out, tokenizer.to_str(pretty=True))
    say(f"wrote {out}: {tokenizer.get_vocab_size()} tokens")
    for directory, group in texts.items():
        say(f"  {directory}: {unknown_token_rate(tokenizer, group).describe()}")
    return 0
