"""What a replay buffer of compressed tokens costs and saves, against one of frames.

Measured at the CPU model (``configs/model/cpu.yaml``, 64 px, 8x8 patches, width 128):

- bytes per stored transition for the compressor's tokens (``stc_src``: 16 STC + 16 SRC), for every
  uncompressed patch token (``compressor=none``: what a token buffer without the compressor would
  hold) and for the raw frames, each with the state, target chunk and pad mask a row carries;
- update steps/s of the decoder from a token buffer (``replay=tokens``) against the whole policy
  from frames through the encoder (``replay=images``), same batch, same loss (``ChunkBCLoss``).

Computed at the paper's scale (``configs/model/openvla_oft_7b.yaml``: 2 cameras at 224 px, LLaMA-2
width 4096, bf16): 160 compressed tokens per transition against 512 uncompressed, against two
224 px frames; and the vision work a token row saves per update (the two ViTs and the compressor,
counted by ``torch.utils.flop_counter`` on the meta device).

    python benchmarks/replay_tokens.py [--steps 30] [--batch-size 64] [--output outputs/benchmarks/replay_tokens.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.data import LazyMemmapStorage, RandomSampler, ReplayBuffer  # noqa: E402

from crl import keys  # noqa: E402
from crl.correction import encode_rows, row_bytes  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules.factory import load_config_group, policy_from_config  # noqa: E402
from crl.objectives import ChunkBCLoss  # noqa: E402

INSTRUCTION = "pick up the red cube and move it to the goal"
ACTION_DIM, PROPRIO_DIM, CHUNK = 4, 16, 8


def rows(n: int, size: int, generator: torch.Generator) -> TensorDict:
    """``n`` training rows as the correction buffer holds them (frames, state, target, pad mask)."""
    return TensorDict({
        (*keys.IMAGE_KEY, "base_camera"): torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=generator),
        keys.STATE_KEY: torch.randn(n, PROPRIO_DIM, generator=generator),
        keys.ACTION_CHUNK_KEY: torch.randn(n, CHUNK, ACTION_DIM, generator=generator),
        keys.ACTION_IS_PAD_KEY: torch.zeros(n, CHUNK, dtype=torch.bool),
    }, [n])


def policy(variant: str):
    return policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", variant),
                              action_dim=ACTION_DIM, proprio_dim=PROPRIO_DIM)


def steps_per_s(loss, params, buffer: ReplayBuffer, steps: int, batch_size: int) -> float:
    optimizer = torch.optim.AdamW(params, lr=1e-4)

    def step():
        batch = buffer.sample(batch_size)
        batch.set_non_tensor(keys.INSTRUCTION_KEY, INSTRUCTION)
        value = loss(batch)["loss_bc"]
        optimizer.zero_grad(set_to_none=True)
        value.backward()
        optimizer.step()

    for _ in range(3):  # warm-up
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - start)


def measured(steps: int, batch_size: int, scratch: Path) -> dict:
    generator = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    data = rows(512, 64, generator)
    out: dict = {"bytes_per_row": {}, "tokens_per_row": {}}
    for variant, name in (("stc_src", "compressed_tokens"), ("none", "patch_tokens")):
        tokens = encode_rows(policy(variant), data[:8], INSTRUCTION)
        out["bytes_per_row"][name] = row_bytes(tokens)
        out["tokens_per_row"][name] = tokens[keys.VISUAL_TOKENS_KEY].shape[1]
    out["bytes_per_row"]["images"] = row_bytes(data)

    model = policy("stc_src")
    frames = ReplayBuffer(storage=LazyMemmapStorage(len(data), scratch_dir=scratch / "frames"), sampler=RandomSampler())
    frames.extend(data)
    out["images_steps_per_s"] = steps_per_s(ChunkBCLoss(model), [p for p in model.parameters()], frames, steps, batch_size)

    tokens = ReplayBuffer(storage=LazyMemmapStorage(len(data), scratch_dir=scratch / "tokens"), sampler=RandomSampler())
    tokens.extend(encode_rows(model, data, INSTRUCTION))
    model.encoder.requires_grad_(False)
    decoder_params = [p for p in model.decoder.parameters() if p.requires_grad]
    out["tokens_steps_per_s"] = steps_per_s(ChunkBCLoss(model.decoder), decoder_params, tokens, steps, batch_size)
    out["speedup"] = out["tokens_steps_per_s"] / out["images_steps_per_s"]
    out["batch_size"], out["steps"] = batch_size, steps
    return out


def paper_scale() -> dict:
    """Bytes per transition at the 7B config, and the encoder work one token row saves per sample."""
    from crl.modules.factory import policy_config
    from crl.modules.flops import count_macs

    model = load_config_group("model", "openvla_oft_7b")
    width, bf16 = model["llm"]["hf_config"]["hidden_size"], 2
    cameras, size = len(model["cameras"]), model["vision"]["image_size"]
    configs = {"compressed_tokens": policy_config(model, load_config_group("compressor", "stc_src")),
               "patch_tokens": policy_config(model, load_config_group("compressor", "none"))}
    tokens = {name: config.visual_tokens for name, config in configs.items()}
    out = {"width": width, "dtype": "bfloat16", "cameras": cameras, "image_size": size, "tokens_per_row": tokens,
           "bytes_per_row": {name: n * width * bf16 for name, n in tokens.items()}}
    out["bytes_per_row"]["images"] = cameras * 3 * size * size  # uint8 frames
    macs = count_macs(configs["compressed_tokens"])  # one forward pass, batch 1
    out["encoder_tmacs_per_sample"] = (macs["vision"] + macs["compressor"] + macs["projector"]) / 1e12
    out["decoder_tmacs_per_sample"] = (macs["llm"] + macs["head"]) / 1e12
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--output", default="outputs/benchmarks/replay_tokens.json")
    args = parser.parse_args()
    import tempfile

    with tempfile.TemporaryDirectory() as scratch:
        result = {"cpu_model": measured(args.steps, args.batch_size, Path(scratch)), "paper_scale": paper_scale(),
                  "threads": torch.get_num_threads()}
    cpu, paper = result["cpu_model"], result["paper_scale"]
    print("bytes per stored transition (CPU model, measured):",
          ", ".join(f"{k} {v:,}" for k, v in cpu["bytes_per_row"].items()))
    print(f"update steps/s at batch {cpu['batch_size']}: images through the encoder {cpu['images_steps_per_s']:.2f}, "
          f"decoder from tokens {cpu['tokens_steps_per_s']:.2f} ({cpu['speedup']:.2f}x)")
    print("bytes per stored transition (7B config, computed):",
          ", ".join(f"{k} {v:,}" for k, v in paper["bytes_per_row"].items()))
    print(f"forward work per sample at the 7B config: encoder {paper['encoder_tmacs_per_sample']:.3f} TMACs (what a token row "
          f"skips), decoder {paper['decoder_tmacs_per_sample']:.3f} TMACs")
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(Path(args.output), json.dumps(result, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
