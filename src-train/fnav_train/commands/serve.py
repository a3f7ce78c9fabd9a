"""``fnav-train serve``: an exported model to robots over HTTP, one episode per robot, frames batched."""

from __future__ import annotations

import argparse
import os
from fnav_train.actions import ACTION_NAMES  # a plain module: cheap to import
from fnav_train.commands.common import PROG, add_command, device_of, positive_int, say


SERVE_HELP = """\
Serve the exported model MODEL_DIR (fnav-train export: config.json + safetensors + tokenizer.json)
over HTTP to robots: one FutureNav agent session per robot and episode, each with its own frame
history and streamed spatial cache, as the released agent keeps them (fnav_train.serve.agent). The
robot starts an episode with its instruction, posts one camera frame per step and gets the action
back, then ends the episode. One model answers every session: frames of several robots waiting
for it are answered together in one batched call (--max-batch, --batch-window), each exactly as
if its robot were served alone.

endpoints (JSON, except the frame bodies):
  POST   /sessions              {"instruction": "...", "episode_id": "..." (optional)}
                                -> 201 {"session": ID, "step": 0, "episode_id", "max_steps"}
  POST   /sessions/ID/frames    body: one RGB frame as JPEG or PNG bytes (Content-Type image/jpeg
                                or image/png) -> 200 {"action": 0..3, "action_name": "MOVE_FORWARD",
                                "step": frames seen so far, "done": true at STOP, "latency_ms",
                                "text": the policy's raw answer}
  DELETE /sessions/ID           -> 200 {"session": ID, "steps": n}
  GET    /health                -> 200 {"model", "device", "sessions", "max_sessions",
                                "batches": model calls by batch size, ...}

  actions: {actions} (VLN-CE's: forward 0.25 m, turns 15 deg).
  Past --max-steps frames the agent says STOP. Errors are JSON {"error": "..."}: 400 no instruction
  or one too long (16 KiB, 1536 tokens), an empty or undecodable frame, a frame of another size than
  the episode's first or one too flat or narrow for the model's spatial fusion; 401 no or a wrong
  bearer token; 404 an unknown session, or one idle longer than --session-timeout (it says it
  expired); 408 a body slower than 30 s; 409 a frame after STOP,
  or a frame or DELETE before the previous frame's answer; 413 a frame over --max-frame-bytes;
  415 a body that is declared as something other than an image; 503 all --max-sessions sessions
  open. A refused request leaves its session as it was.

  security: with --token (or FNAV_SERVE_TOKEN) every request needs the header
  "Authorization: Bearer TOKEN"; listening on anything but loopback needs a token.""".replace(
    "{actions}", ", ".join(f"{index} {name}" for index, name in enumerate(ACTION_NAMES)))


SERVE_EXAMPLES = """\
examples:
  # on the GPU machine, reachable from the robot's network (every request then carries the token)
  export FNAV_SERVE_TOKEN=$(python -c 'import secrets; print(secrets.token_hex(16))')
  fnav-train serve models/futurenav-r1 --host 0.0.0.0 --port 8765 --device cuda

  # a tiny run's export (its tokenizer.json is the run's own word vocabulary), with the run's prompt
  fnav-train serve models/world-tiny --min-pixels 4096 --max-pixels 4096 --vggt-width 56 --no-system-prompt

  # by hand with curl (the Authorization header only where the server has a token)
  auth="Authorization: Bearer $FNAV_SERVE_TOKEN"
  curl -s -X POST gpu-server:8765/sessions -H "$auth" -H 'Content-Type: application/json' \\
      -d '{"instruction": "Walk past the sofa and stop at the door."}'      # -> {"session": "9f2c...", ...}
  curl -s -X POST gpu-server:8765/sessions/9f2c.../frames -H "$auth" -H 'Content-Type: image/jpeg' \\
      --data-binary @frame.jpg                                              # -> {"action": 1, ...}
  curl -s -X DELETE gpu-server:8765/sessions/9f2c... -H "$auth"

  # the robot's loop in Python (the standard library only; camera and robot are yours)
  import json, os, urllib.request
  TOKEN = os.environ["FNAV_SERVE_TOKEN"]  # the server's
  def call(method, path, body=b"", kind="application/json"):
      headers = {"Content-Type": kind, "Authorization": "Bearer " + TOKEN}
      request = urllib.request.Request("http://gpu-server:8765" + path, body, headers, method=method)
      with urllib.request.urlopen(request) as reply:
          return json.load(reply)
  session = call("POST", "/sessions", json.dumps({"instruction": "Go to the kitchen."}).encode())["session"]
  while True:
      reply = call("POST", f"/sessions/{session}/frames", camera.jpeg(), "image/jpeg")
      if reply["done"]:
          break
      robot.execute(reply["action_name"])
  call("DELETE", f"/sessions/{session}")
"""


def add_serve_command(subcommands) -> None:
    parser = add_command(subcommands, "serve", "serve an exported model to robots over HTTP",
                          SERVE_HELP, SERVE_EXAMPLES)
    parser.add_argument("model_dir", metavar="MODEL_DIR", help="an exported model directory (fnav-train export)")
    # The defaults are fnav_train.serve's (DEFAULT_*); that module is not imported here, to keep --help fast.
    parser.add_argument("--host", default="127.0.0.1",
                        help="the address to listen on (default %(default)s; 0.0.0.0 for every interface)")
    parser.add_argument("--port", type=int, default=8765, help="the TCP port (default %(default)s)")
    parser.add_argument("--token", metavar="TOKEN",
                        help="the bearer token every request must carry (default: $FNAV_SERVE_TOKEN; required "
                             "unless --host is loopback)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="where the model runs (auto: the first GPU if there is one)")
    parser.add_argument("--tokenizer", metavar="FILE",
                        help="the tokenizer.json (default: MODEL_DIR/tokenizer.json, which fnav-train export "
                             "writes)")
    parser.add_argument("--max-frame-bytes", type=positive_int, default=8 * 2**20, metavar="N",
                        help="largest frame body accepted, in bytes (default %(default)s, 8 MiB)")
    parser.add_argument("--session-timeout", type=float, default=300.0, metavar="SECONDS",
                        help="a session idle this long expires (default %(default)s)")
    parser.add_argument("--queue-timeout", type=float, default=60.0, metavar="SECONDS",
                        help="a frame still waiting for the model after this long is answered 503, unused (default "
                             "%(default)s)")
    parser.add_argument("--body-timeout", type=float, default=30.0, metavar="SECONDS",
                        help="a request body not received within this long is answered 408 (default %(default)s)")
    parser.add_argument("--max-sessions", type=positive_int, default=64, metavar="N",
                        help="sessions open at once; more are refused with 503 (default %(default)s)")
    parser.add_argument("--max-batch", type=positive_int, default=16, metavar="N",
                        help="the most robots' frames answered in one batched model call (default %(default)s)")
    parser.add_argument("--batch-window", type=float, default=0.01, metavar="SECONDS",
                        help="the longest a frame waits, the model being free, for the frames expected to join its "
                             "batch: those of robots answered with it, a body arriving, a new session's first; a lone "
                             "robot waits for none (default %(default)s; 0: never waits)")
    parser.add_argument("--max-steps", type=positive_int, metavar="N",
                        help="the agent says STOP past N frames (default: the released agent's 500)")
    parser.add_argument("--max-encoded-frames", type=positive_int, metavar="N",
                        help="frames per session whose vision output is kept (default: one prompt's, max history + "
                             "1); others keep only their JPEG bytes and are encoded again when shown")
    parser.add_argument("--pixel-threads", type=positive_int, metavar="N",
                        help="threads decoding and resizing a batch's frames (default: the cores, at most 8)")
    prompt = parser.add_argument_group("the agent's prompt (default: the released agent's, its text the export's; "
                                       "set them as the model trained, e.g. a tiny run's data.min_pixels)")
    prompt.add_argument("--max-history", type=positive_int, metavar="N", help="history frames shown per step")
    prompt.add_argument("--min-pixels", type=positive_int, metavar="N", help="Qwen image pixels, at least")
    prompt.add_argument("--max-pixels", type=positive_int, metavar="N", help="Qwen image pixels, at most")
    prompt.add_argument("--vggt-width", type=positive_int, metavar="N", help="the spatial encoder's image width")
    prompt.add_argument("--no-system-prompt", action="store_true",
                        help="no system turn, whatever the export keeps (an fnav export keeps its run's prompt: a "
                             "run with data.system_prompt: null, as world-cpu.yaml's, is served without one anyway)")
    prompt.add_argument("--user-template", metavar="TEXT",
                        help="the user text after the images, as the run's data.user_template ({instruction}, and "
                             "{step} for a model whose prompt shows the step); default: the export's, else the "
                             "released text")
    parser.set_defaults(handler=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    from fnav_train.run.schema import NO_INSTRUCTION, ConfigError
    from fnav_train.run.model import RunError

    if not args.session_timeout > 0:
        raise ConfigError(f"--session-timeout must be > 0, got {args.session_timeout}")
    if not args.queue_timeout > 0:
        raise ConfigError(f"--queue-timeout must be > 0, got {args.queue_timeout}")
    if not args.body_timeout > 0:
        raise ConfigError(f"--body-timeout must be > 0, got {args.body_timeout}")
    if not args.batch_window >= 0:
        raise ConfigError(f"--batch-window must be >= 0, got {args.batch_window}")
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be 0..65535, got {args.port}")
    from fnav_train.model.weights import CheckpointMismatchError
    from fnav_train.serve.server import TOKEN_ENVIRONMENT, serve

    device = device_of(args.device)
    settings = {name: getattr(args, name) for name in ("max_steps", "max_history", "min_pixels", "max_pixels",
                                                       "vggt_width", "max_encoded_frames")
                if getattr(args, name) is not None}
    if args.pixel_threads is not None:
        settings["threads"] = args.pixel_threads
    if args.no_system_prompt:
        settings["system_prompt"] = None
    if args.user_template is not None:
        if "{instruction}" not in args.user_template:
            raise ConfigError(f"--user-template {NO_INSTRUCTION}")
        settings["user_template"] = args.user_template
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENVIRONMENT) or None
    try:
        serve(args.model_dir, args.host, args.port, device, tokenizer=args.tokenizer,
              max_frame_bytes=args.max_frame_bytes, session_timeout=args.session_timeout,
              max_sessions=args.max_sessions, token=token, queue_timeout=args.queue_timeout,
              body_timeout=args.body_timeout,
              max_batch=args.max_batch, batch_window=args.batch_window, report=say,
              **settings)
    except (FileNotFoundError, ValueError, CheckpointMismatchError) as e:
        raise RunError(f"{PROG} serve {args.model_dir}: {e}") from None
    except OSError as e:  # the address is in use, or not ours
        raise RunError(f"{PROG} serve: cannot listen on {args.host}:{args.port}: {e}") from None
    return 0
