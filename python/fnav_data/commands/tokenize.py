"""``fnav-data tokenize``: a dataset's prompts tokenised once (its text cache)."""

from __future__ import annotations

import argparse
import json
import textwrap
import time


def add_tokenize_command(subcommands) -> None:
    t = subcommands.add_parser(
        "tokenize",
        help="tokenise the dataset's prompts once, so that loaders start without parsing tokenizer.json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            Parsing Qwen3's tokenizer.json takes 0.5-0.8 s, most of a loader's time to its first batch.
            This writes DIR/text/KEY/ (KEY: the tokenizer file's digest and the prompt options): the
            special ids, the prompt's fixed pieces, the answers and each episode's user text, tokenised.
            FutureNavDataset(DIR, TOKENIZER) then takes the ids from there (the same ids), and parses the
            tokenizer only for a text the cache does not hold. Rerun after changing the prompt options.

            example:
              fnav-data tokenize data/r2r --tokenizer /models/Qwen3-VL-4B-Instruct/tokenizer.json"""),
    )
    t.add_argument("path")
    t.add_argument("--tokenizer", required=True, help="the model's tokenizer.json")
    t.add_argument("--system-prompt", help="the system turn (default: the released evaluation prompt)")
    t.add_argument("--no-system-prompt", action="store_true", help="prompts without a system turn")
    t.add_argument("--user-template", help="the user text after the images, with {instruction} "
                                           "(default: the released evaluation text)")
    t.add_argument("-q", "--quiet", action="store_true")
    t.set_defaults(handler=_cmd_tokenize)


def _cmd_tokenize(args) -> int:
    from fnav_data._core import DEFAULT_PROMPT
    from fnav_data.text import DEFAULT_SYSTEM_PROMPT
    from fnav_data.text import write_text_cache

    system_prompt = None if args.no_system_prompt else (args.system_prompt or DEFAULT_SYSTEM_PROMPT)
    t0 = time.perf_counter()
    root = write_text_cache(args.path, args.tokenizer, progress=not args.quiet, system_prompt=system_prompt,
                            user_template=args.user_template or DEFAULT_PROMPT)
    meta = json.loads((root / "meta.json").read_text())
    print(f"text cache {root}: {meta['episodes']:,} episodes' prompts, {time.perf_counter() - t0:.1f} s")
    return 0
