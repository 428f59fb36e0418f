"""The real-size side of docs/benchmarks.md: a random-weight checkpoint with the exact
Qwen2.5-VL-3B architecture, and transformers' load, prefill and logits on it, to hold
`maxv1 inspect` against.

  write DIR       the checkpoint: the hub's flat 3B config.json (maxv1-model/tests/fixtures/config/
                  qwen2_5_vl_3b_hub.json) with its token ids moved to those of the tiny Qwen2-style
                  tokenizer it ships with (tests/fixtures/tokenizer; the ids are config values, not
                  architecture), bf16 weights built on the meta device then filled (seed 0), saved
                  as 2 shards with the head tied, and preprocessor_config.json with max_pixels =
                  1433600 (configs/paper-qwen2.5-vl-3b.toml's: a 1600x900 frame -> 1596x896).
  run DIR         times `from_pretrained(dtype=float32)` and one prefill (vision tower + decoder
                  over the prompt, logits for every position as transformers computes them),
                  prints the peak RSS, and writes the prompt's ids and its last 16 logit rows;
                  `--decode N` then times N greedy cached steps (`maxv1 inspect --generate N`).
  load DIR        times `from_pretrained` alone (`--precision f32 | bf16`) and prints the memory it
                  holds then (anonymous and file-backed: in bf16 transformers keeps the parameters in
                  the mapped shards, copying nothing), then the time to read every parameter once
                  (where the deferred page reads are paid).
  train DIR       one LoRA training step of the planner on it, timed (`train` below).
  compare REF DUMP   REF from `run --out`, DUMP from `maxv1 inspect --dump`: the largest
                  difference on those rows relative to the largest logit, and the argmax of each.

Usage (torch 2.15, transformers 5.27.1, one process at a time on an idle machine):
  python tools/qwen3b_bench.py write /tmp/qwen3b
  OMP_NUM_THREADS=2 python tools/qwen3b_bench.py run /tmp/qwen3b --image frame.png \
      --prompt "You want turn left." --attn sdpa --out /tmp/ref.safetensors
  maxv1 inspect --model /tmp/qwen3b --image frame.png --prompt "You want turn left." --dump /tmp/dump.safetensors
  python tools/qwen3b_bench.py compare /tmp/ref.safetensors /tmp/dump.safetensors
  OMP_NUM_THREADS=2 python tools/qwen3b_bench.py load /tmp/qwen3b --precision bf16   # against the load
      # time `maxv1 inspect --model /tmp/qwen3b --precision bf16 ...` prints first
  OMP_NUM_THREADS=2 python tools/qwen3b_bench.py train /tmp/qwen3b --image frame.png --prompt "..." \
      --precision bf16 --steps 2        # needs peft; against `maxv1 train --lora-rank 16 --precision bf16`
"""
import argparse
import json
import pathlib
import resource
import shutil
import time

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from qwen_random import reinit
from torch_planner import teacher_forced_loss, waypoint_head

ROOT = pathlib.Path(__file__).resolve().parent.parent / "maxv1-model" / "tests" / "fixtures"
TOK = ROOT / "tokenizer"
LAST = 16


def tokenizer():
    from transformers import PreTrainedTokenizerFast

    tok = PreTrainedTokenizerFast(tokenizer_file=str(TOK / "tokenizer.json"), eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tok.chat_template = json.loads((TOK / "tokenizer_config.json").read_text())["chat_template"]
    return tok


def flat_config(tok):
    flat = json.loads((ROOT / "config" / "qwen2_5_vl_3b_hub.json").read_text())
    ids = {k: tok.convert_tokens_to_ids(t) for k, t in [
        ("bos_token_id", "<|endoftext|>"), ("eos_token_id", "<|im_end|>"), ("vision_start_token_id", "<|vision_start|>"),
        ("vision_end_token_id", "<|vision_end|>"), ("vision_token_id", "<|vision_pad|>"),
        ("image_token_id", "<|image_pad|>"), ("video_token_id", "<|video_pad|>")]}
    flat.update(ids)
    return flat


def write(out):
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    torch.manual_seed(0)
    tok = tokenizer()
    flat = flat_config(tok)
    with torch.device("meta"):
        model = Qwen2_5_VLForConditionalGeneration._from_config(Qwen2_5_VLConfig(**flat), dtype=torch.bfloat16)
    model.to_empty(device="cpu")
    reinit(model)
    model.tie_weights()
    if out.exists():
        shutil.rmtree(out)
    model.save_pretrained(out, max_shard_size="4GB")
    (out / "config.json").write_text(json.dumps(flat, indent=2) + "\n")
    for f in ["tokenizer.json", "tokenizer_config.json"]:
        shutil.copy(TOK / f, out / f)
    (out / "preprocessor_config.json").write_text(json.dumps({"min_pixels": 3136, "max_pixels": 1433600, "patch_size": 14,
                                                           "merge_size": 2, "temporal_patch_size": 2}) + "\n")
    n = sum(p.numel() for p in model.parameters())
    print(f"{out}: {n / 1e9:.3f} B parameters (tied head counted once)", sorted(p.name for p in out.iterdir()))


def inputs(d, image, prompt, tok):
    from PIL import Image
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    pre = json.loads((d / "preprocessor_config.json").read_text())
    proc = Qwen2VLImageProcessorPil(min_pixels=pre["min_pixels"], max_pixels=pre["max_pixels"])
    vis = proc(images=[Image.open(image).convert("RGB")], return_tensors="np")
    grid = vis["image_grid_thw"]
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
    text = tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    text = text.replace("<|image_pad|>", "<|image_pad|>" * (int(np.prod(grid[0])) // 4))
    ids = torch.tensor([tok(text, add_special_tokens=False)["input_ids"]])
    mm = (ids == tok.convert_tokens_to_ids("<|image_pad|>")).long()
    return dict(input_ids=ids, attention_mask=torch.ones_like(ids), mm_token_type_ids=mm,
                pixel_values=torch.from_numpy(vis["pixel_values"]), image_grid_thw=torch.from_numpy(grid))


def peak_gib():
    # ru_maxrss is in KiB on Linux.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def rss_gib():
    fields = {}
    for line in open("/proc/self/status"):
        key = line.split(":")[0]
        if key in ("VmRSS", "RssAnon", "RssFile"):
            fields[key] = int(line.split()[1]) / 2**20
    return ", ".join(f"{k} {v:.2f} GiB" for k, v in fields.items())


def load(a):
    from transformers import Qwen2_5_VLForConditionalGeneration

    torch.set_num_threads(a.threads)
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[a.precision]
    t = time.perf_counter()
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(a.dir, dtype=dtype).eval()
    print(f"from_pretrained ({a.precision}): {time.perf_counter() - t:.2f} s; {rss_gib()}")
    t = time.perf_counter()
    with torch.no_grad():
        total = sum(float(p.float().sum()) for p in model.parameters())
    print(f"then reading every parameter once: {time.perf_counter() - t:.2f} s; {rss_gib()} (sum {total:.3e})")


def run(a):
    from transformers import Qwen2_5_VLForConditionalGeneration

    torch.set_num_threads(a.threads)
    tok = tokenizer()
    x = inputs(a.dir, a.image, a.prompt, tok)
    t = time.perf_counter()
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(a.dir, dtype=torch.float32, attn_implementation=a.attn).eval()
    load = time.perf_counter() - t
    print(f"from_pretrained (f32, {a.attn}): {load:.2f} s; peak RSS {peak_gib():.2f} GiB")
    grid = x["image_grid_thw"][0].tolist()
    print(f"grid {grid}: {grid[1] * grid[2]} patches, {grid[1] * grid[2] // 4} image tokens; prompt {x['input_ids'].shape[1]} tokens")
    with torch.no_grad():
        t = time.perf_counter()
        out = model(**x, use_cache=True)
        prefill = time.perf_counter() - t
    logits = out.logits[0, -LAST:].float().numpy()
    print(f"prefill ({a.attn}, {a.threads} threads): {prefill:.2f} s; peak RSS {peak_gib():.2f} GiB; argmax of the last position {int(logits[-1].argmax())}")
    if a.decode:
        decode_steps(model, x, out, a)
    if a.out:
        save_file({"input_ids": x["input_ids"][0].numpy().astype(np.int64), "last_logits": logits}, str(a.out))


def decode_steps(model, x, out, a):
    """Greedy cached decoding after the prefill, as `maxv1 inspect --generate N` times it: each step
    one token through the decoder against the filled cache, and the head over its hidden state."""
    ids, cache = [int(out.logits[0, -1].argmax())], out.past_key_values
    with torch.no_grad():
        t = time.perf_counter()
        for _ in range(a.decode):
            step = model(input_ids=torch.tensor([[ids[-1]]]), past_key_values=cache, use_cache=True)
            cache = step.past_key_values
            ids.append(int(step.logits[0, -1].argmax()))
        took = time.perf_counter() - t
    print(f"greedy {a.decode} tokens in {took:.2f} s ({took / a.decode * 1e3:.1f} ms per cached step): {ids[1:]}")


LORA_TARGETS = r"model\.language_model\.layers\.\d+\.(self_attn\.(q_proj|k_proj|v_proj|o_proj)|mlp\.(gate_proj|up_proj|down_proj))"


def train(a):
    """One training step as `maxv1 train --lora-rank R --set gradient_checkpointing=true` takes it:
    LoRA (PEFT) on the decoder's seven projections, alpha = 2 R, the vision tower frozen, the
    planner's teacher-forced loss (tools/torch_planner.py), backward with the decoder
    checkpointed, gradient clipping, AdamW."""
    from peft import LoraConfig, get_peft_model
    from transformers import Qwen2_5_VLForConditionalGeneration

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    tok = tokenizer()
    x = inputs(a.dir, a.image, a.prompt, tok)
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[a.precision]
    t = time.perf_counter()
    vlm = Qwen2_5_VLForConditionalGeneration.from_pretrained(a.dir, dtype=dtype, attn_implementation=a.attn)
    print(f"from_pretrained ({a.precision}, {a.attn}): {time.perf_counter() - t:.2f} s; peak RSS {peak_gib():.2f} GiB")
    vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    model = get_peft_model(vlm, LoraConfig(r=a.lora_rank, lora_alpha=2 * a.lora_rank, lora_dropout=0.0,
                                           target_modules=LORA_TARGETS))
    model.train()
    head = waypoint_head(vlm.config.text_config.hidden_size, dtype)
    params = [p for p in model.parameters() if p.requires_grad] + list(head.parameters())
    print(f"{sum(p.numel() for p in params) / 1e6:.2f} M parameters trained")
    opt = torch.optim.AdamW(params, lr=1e-5, weight_decay=0.0)
    pad = tok.convert_tokens_to_ids("<|image_pad|>")
    ids = torch.cat([x["input_ids"], torch.full((1, 10), tok.convert_tokens_to_ids("<|endoftext|>"))], 1)
    target = torch.randn(1, 10, 2) * 10
    print(f"sequence {ids.shape[1]} tokens ({int((ids == pad).sum())} image tokens, 10 waypoint tokens)")
    for k in range(a.steps):
        t = time.perf_counter()
        loss = teacher_forced_loss(vlm.model, head, ids, x["pixel_values"].to(dtype), x["image_grid_thw"], pad, target,
                                   train_vision=False)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        print(f"step {k + 1}: loss {loss.item():.3f}, {time.perf_counter() - t:.2f} s; peak RSS {peak_gib():.2f} GiB")


def compare(ref_path, dump_path):
    ref, dump = load_file(str(ref_path)), load_file(str(dump_path))
    if not np.array_equal(ref["input_ids"], dump["input_ids"]):
        raise SystemExit(f"the prompts differ: {len(ref['input_ids'])} and {len(dump['input_ids'])} tokens")
    r = ref["last_logits"]
    m = dump["logits"][-r.shape[0]:]
    rel = float(np.abs(r - m).max() / np.abs(r).max())
    same = [int(a) == int(b) for a, b in zip(r.argmax(-1), m.argmax(-1))]
    print(f"last {r.shape[0]} positions of {len(ref['input_ids'])}: max |diff| / max |logit| = {rel:.3e} "
          f"(max |logit| {float(np.abs(r).max()):.3f}); argmax equal at {sum(same)} of {len(same)}, "
          f"last position {int(r[-1].argmax())} vs {int(m[-1].argmax())}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    w.add_argument("dir", type=pathlib.Path)
    def on_a_frame(name):
        # The arguments of the subcommands that run the model on one image and prompt.
        p = sub.add_parser(name)
        p.add_argument("dir", type=pathlib.Path)
        p.add_argument("--image", type=pathlib.Path, required=True)
        p.add_argument("--prompt", required=True)
        p.add_argument("--attn", choices=["eager", "sdpa"], default="sdpa")
        p.add_argument("--threads", type=int, default=2)
        return p

    r = on_a_frame("run")
    r.add_argument("--out", type=pathlib.Path)
    r.add_argument("--decode", type=int, default=0, help="then greedy-decode this many tokens, timed")
    t = on_a_frame("train")
    t.add_argument("--precision", choices=["f32", "bf16"], default="f32")
    t.add_argument("--lora-rank", type=int, default=16)
    t.add_argument("--steps", type=int, default=1)
    lo = sub.add_parser("load")
    lo.add_argument("dir", type=pathlib.Path)
    lo.add_argument("--precision", choices=["f32", "bf16"], default="bf16")
    lo.add_argument("--threads", type=int, default=2)
    c = sub.add_parser("compare")
    c.add_argument("ref", type=pathlib.Path)
    c.add_argument("dump", type=pathlib.Path)
    a = ap.parse_args()
    if a.cmd == "write":
        write(a.dir)
    elif a.cmd == "run":
        run(a)
    elif a.cmd == "train":
        train(a)
    elif a.cmd == "load":
        load(a)
    else:
        compare(a.ref, a.dump)


if __name__ == "__main__":
    main()
