"""A bare Zenoh echo of the predict contract: the floor `ffcomp bench service` compares the server to.

    python -m bench.service_echo --listen tcp/127.0.0.1:7450 [--prefix ffcomp-echo] [Zenoh flags]

It declares the same predict queryables as the server (``<prefix>/robot/*/predict`` and
``<prefix>/batch/predict``) with the same
transport settings, decodes each request with schemas.codec and answers a valid PredictReply with
zero compensation (v_cmd = v_des). So echo-vs-server isolates what the server adds (fleet lookup,
input checks, model, command history, learning) from Zenoh + msgpack. Observations are not
subscribed: a bare echo does no learning. It announces itself with a liveliness token like the
server, and exits cleanly on SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from ffcomp.schemas import codec, keys, zconf

def _zero_reply(req: dict) -> bytes:
    """A valid PredictReply with zero compensation (v_cmd = v_des), encoded as the server encodes."""
    v = req["v_des"]
    return codec.encode_predict_reply(req["seq"], req["t"], [0.0] * len(v), v, False, 0, 0, False)


def make_handler():
    import zenoh

    encoding = zenoh.Encoding(keys.ENC_MSGPACK)

    def on_query(query) -> None:
        try:
            req = codec.decode_predict_request(query.payload.to_bytes() if query.payload is not None else None)
            query.reply(query.key_expr, _zero_reply(req), encoding=encoding)
        except codec.MessageError as err:
            query.reply_err(codec.encode(codec.error_of(err)), encoding=encoding)

    def on_batch(query) -> None:
        try:
            items = codec.decode_predict_batch_request(query.payload.to_bytes() if query.payload is not None else None)
            answers = []
            for robot, item in items.items():
                try:
                    answers.append((robot, _zero_reply(codec.check_predict_request_item(robot, item))))
                except codec.MessageError as err:
                    answers.append((robot, codec.encode(codec.error_of(err))))
            query.reply(query.key_expr, codec.encode_predict_batch_reply(answers), encoding=encoding)
        except codec.MessageError as err:
            query.reply_err(codec.encode(codec.error_of(err)), encoding=encoding)

    return on_query, on_batch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.service_echo", description=__doc__.split("\n")[0])
    parser.add_argument("--prefix", default="ffcomp-echo", help="key prefix (default: ffcomp-echo)")
    zconf.add_zenoh_args(parser)
    args = parser.parse_args(argv)
    import zenoh

    conf = zconf.zenoh_config(args, default_listen=[zconf.DEFAULT_SERVER_ENDPOINT])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        on_query, on_batch = make_handler()
        queryables = [session.declare_queryable(keys.predict_wildcard(args.prefix), on_query),
                      session.declare_queryable(keys.batch_predict_key(args.prefix), on_batch)]
        token = session.liveliness().declare_token(keys.server_token_key(f"echo-{os.getpid()}", args.prefix))
        print(f"echo ready on prefix {args.prefix}", flush=True)
        while not stop.wait(0.2):
            pass
        token.undeclare()
        for queryable in queryables:
            queryable.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
