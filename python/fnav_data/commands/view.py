"""``fnav-data view``: a built dataset as a page to open in a browser (``fnav_data.pages.view_dataset``)."""

from __future__ import annotations

import argparse
import sys

from fnav_data import _core
from fnav_data.pages.dataset_page import DEFAULT_EPISODES, view_dataset
from fnav_data.pixels import QWEN3_VL_MAX_PIXELS, QWEN3_VL_MIN_PIXELS
from fnav_data.text import DEFAULT_SYSTEM_PROMPT


VIEW_HELP = """\
Write a page (DIR/index.html and its images, no network needed: open it from the file system)
showing the dataset's episodes: the frames with each one's action, the instruction, every step's
prompt exactly as the training loader gives it (its tokens, decoded one by one, and the history
frames it shows), the next-frame feature target's statistics, and the manifest's sources and
counts. Reads go through the loader's verified reads: a damaged episode is shown as its error
(file, sample, frame) and the command exits 1."""

VIEW_EXAMPLES = """\
examples:
  fnav-data view datasets/r2r --tokenizer /models/Qwen3-VL-4B-Instruct/tokenizer.json --out views/r2r
  fnav-data view fnav-demo/datasets/train --tokenizer fnav-demo/run/tokenizer.json --no-system-prompt \\
      --min-pixels 4096 --max-pixels 4096 --episode 17 --episode 42 --out views/demo
  then open views/r2r/index.html in a browser (file:// is enough)"""


def add_view_command(subcommands) -> None:
    v = subcommands.add_parser("view", help="a dataset's episodes as a page to open in a browser",
                               description=VIEW_HELP, epilog=VIEW_EXAMPLES,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
    v.add_argument("path", metavar="DATASET")
    v.add_argument("--out", required=True, metavar="DIR", help="where the page goes (DIR/index.html)")
    v.add_argument("--tokenizer", required=True, help="the model's tokenizer.json (a tiny run's RUN/tokenizer.json)")
    v.add_argument("--episode", action="append", metavar="ID", dest="episodes",
                   help="an episode id to show (repeatable; default: the first --first)")
    v.add_argument("--first", type=int, default=DEFAULT_EPISODES, metavar="N",
                   help="without --episode, the first N episodes (default %(default)s)")
    v.add_argument("--features", metavar="NAME", help="the feature cache whose targets are shown (default: the first)")
    v.add_argument("--system-prompt", help="the system turn (default: the released evaluation prompt)")
    v.add_argument("--no-system-prompt", action="store_true", help="prompts without a system turn (a run's "
                   "data.system_prompt: null)")
    v.add_argument("--user-template", help="the user text after the images, with {instruction}")
    v.add_argument("--min-pixels", type=int, default=QWEN3_VL_MIN_PIXELS, help="Qwen3-VL's lower pixel limit "
                   "(default %(default)s; a run's data.min_pixels)")
    v.add_argument("--max-pixels", type=int, default=QWEN3_VL_MAX_PIXELS, help="the upper one (default %(default)s)")
    v.add_argument("--qwen-source", choices=("frame", "vggt"), default=_core.DEFAULT_QWEN_SOURCE,
                   help="the Qwen3-VL input from each frame or from the VGGT crop (default %(default)s)")
    v.set_defaults(handler=_cmd_view)


def _cmd_view(args) -> int:
    system_prompt = None if args.no_system_prompt else (args.system_prompt or DEFAULT_SYSTEM_PROMPT)
    result = view_dataset(args.path, args.out, args.tokenizer, episodes=args.episodes, first=args.first,
                          features=args.features, system_prompt=system_prompt,
                          user_template=args.user_template or _core.DEFAULT_PROMPT, min_pixels=args.min_pixels,
                          max_pixels=args.max_pixels, qwen_source=args.qwen_source)
    print(f"wrote {result.page}: {result.episodes} episodes; open it in a browser")
    if result.problems:
        # The page shows every damaged episode; the first is the command's error (exit 1, with its hint).
        print(f"{len(result.problems)} episode(s) could not be read; the page shows each", file=sys.stderr)
        raise result.problems[0]
    return 0
