"""A Triton client against `cknet serve`: the KServe Open Inference Protocol v2 with the real
`tritonclient[grpc]` package, which speaks to cknet as it would to Triton or KServe.

    python oip_client.py 127.0.0.1:50051 [--model mountaincar] [--json]

Checks liveness, readiness and metadata, encodes random frames (`frames` -> `latent`) and rolls the
latent system out under random controls (`latent` + `controls` -> `latents`). With --json it prints
one JSON object with the answers (what python/tests/test_oip.py compares with the native API).
"""

import argparse
import json

import numpy as np
import tritonclient.grpc as triton
from tritonclient.utils import InferenceServerException


def infer_input(name, array):
    t = triton.InferInput(name, list(array.shape), "FP32")
    t.set_data_from_numpy(array)
    return t


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("addr")
    parser.add_argument("--model", default="mountaincar")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    client = triton.InferenceServerClient(url=args.addr)
    meta = client.get_model_metadata(args.model, as_json=True)
    frames_meta = next(i for i in meta["inputs"] if i["name"] == "frames")
    c, h, w = (int(d) for d in frames_meta["shape"][1:])
    controls_meta = next(i for i in meta["inputs"] if i["name"] == "controls")
    n = int(controls_meta["shape"][2])
    rng = np.random.default_rng(0)
    frames = (rng.random((3, c, h, w)) > 0.97).astype(np.float32)
    encoded = client.infer(
        args.model,
        [infer_input("frames", frames)],
        outputs=[triton.InferRequestedOutput("latent")],
        request_id="oip-encode",
    )
    latent = encoded.as_numpy("latent")
    controls = rng.uniform(-1, 1, (4, 10, n)).astype(np.float32)
    rolled = client.infer(args.model, [infer_input("latent", latent[:1]), infer_input("controls", controls)])
    latents = rolled.as_numpy("latents")
    try:
        client.infer(args.model, [infer_input("frames", frames[:, :, :1, :])])
        refused = None
    except InferenceServerException as e:
        refused = {"status": e.status(), "message": e.message()}
    answers = {
        "live": client.is_server_live(),
        "ready": client.is_server_ready(),
        "model_ready": client.is_model_ready(args.model),
        "unknown_model_ready": client.is_model_ready("no-such-model"),
        "server": client.get_server_metadata(as_json=True),
        "metadata": meta,
        "frames": frames.tolist(),
        "latent": latent.tolist(),
        "request_id": encoded.get_response(as_json=True).get("id", ""),
        "controls": controls.tolist(),
        "latents": latents.tolist(),
        "readout": None if rolled.as_numpy("readout") is None else rolled.as_numpy("readout").tolist(),
        "refused": refused,
    }
    if args.json:
        print(json.dumps(answers))
    else:
        print(f"live {answers['live']}, ready {answers['ready']}, model {args.model} ready {answers['model_ready']}")
        print(f"encoded {frames.shape} -> latent {latent.shape}; rolled out {controls.shape} -> latents {latents.shape}")
        print(f"a frame of the wrong size: {refused}")


if __name__ == "__main__":
    main()
