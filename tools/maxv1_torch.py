"""Max-V1 in PyTorch: a maxv1 checkpoint folder run with transformers' Qwen2.5-VL and the
waypoint head, reproducing `maxv1 predict` (and `MaxV1::decode_waypoints`) number for number.

A maxv1 checkpoint is a transformers model folder plus `waypoint_head.safetensors` (the head,
PyTorch layout: `waypoint_head.{enc1,enc2,dec1,dec2}.{weight,bias}`) and `maxv1.json` (the
waypoint token, the coordinate scale, where the image stands in the user turn). Decoding, as
the paper's Fig. 2 and maxv1-model's planner: the prompt (the image before the text, or after it
under `"image_position": "after_text"`, through the checkpoint's chat template) is
prefilled once; then for t = 1..10 the waypoint token's embedding plus enc(w_{t-1}) (w_0 = 0)
is fed at position prompt_len + t - 1 + rope_delta, and the final hidden state decodes to w_t:

    enc(w) = enc2(gelu(enc1(w / 10)))        dec(h) = 10 * dec2(gelu(dec1(h)))

Usage: pip install torch "transformers>=5" safetensors pillow
       python tools/maxv1_torch.py CKPT --image IMG --prompt TEXT [--out reference.json]
With --fixture it writes maxv1-model/tests/fixtures/tiny/maxv1/reference.json for the
committed tiny checkpoint (tests/torch_parity.rs in maxv1-model compares against it).
"""
import argparse
import json
import pathlib

import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file
from transformers import PreTrainedTokenizerFast, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

NUM_WAYPOINTS = 10
FIXTURE = pathlib.Path(__file__).resolve().parent.parent / "maxv1-model" / "tests" / "fixtures" / "tiny"
FIXTURE_PROMPT = "You are driving on a road. Predict 10 waypoints, every 0.5s."


class WaypointHead(torch.nn.Module):
    def __init__(self, d):
        super().__init__()
        self.enc1, self.enc2 = torch.nn.Linear(2, d), torch.nn.Linear(d, d)
        self.dec1, self.dec2 = torch.nn.Linear(d, d), torch.nn.Linear(d, 2)

    def encode(self, prev, scale):
        return self.enc2(F.gelu(self.enc1(prev / scale)))

    def decode(self, h, scale):
        return self.dec2(F.gelu(self.dec1(h))) * scale


class MaxV1(torch.nn.Module):
    def __init__(self, ckpt: pathlib.Path):
        super().__init__()
        self.vlm = Qwen2_5_VLForConditionalGeneration.from_pretrained(ckpt, dtype=torch.float32).eval()
        self.settings = json.loads((ckpt / "maxv1.json").read_text())
        d = self.vlm.config.text_config.hidden_size
        self.head = WaypointHead(d)
        head = load_file(str(ckpt / "waypoint_head.safetensors"))
        self.head.load_state_dict({k.removeprefix("waypoint_head."): v.float() for k, v in head.items()})
        self.tok = PreTrainedTokenizerFast(tokenizer_file=str(ckpt / "tokenizer.json"))
        self.tok.chat_template = (ckpt / "chat_template.jinja").read_text()
        pp = json.loads((ckpt / "preprocessor_config.json").read_text())
        self.images = Qwen2VLImageProcessorPil(min_pixels=pp["min_pixels"], max_pixels=pp["max_pixels"],
                                               patch_size=pp["patch_size"], merge_size=pp["merge_size"],
                                               temporal_patch_size=pp["temporal_patch_size"],
                                               image_mean=pp["image_mean"], image_std=pp["image_std"])
        self.waypoint_id = self.tok.convert_tokens_to_ids(self.settings["waypoint_token"])
        self.image_pad = self.tok.convert_tokens_to_ids("<|image_pad|>")

    def inputs(self, image: Image.Image, prompt: str):
        vis = self.images(images=[image], return_tensors="pt")
        parts = [{"type": "image"}, {"type": "text", "text": prompt}]
        if self.settings.get("image_position", "before_text") == "after_text":
            parts.reverse()
        messages = [{"role": "user", "content": parts}]
        text = self.tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        merge = self.vlm.config.vision_config.spatial_merge_size
        text = text.replace("<|image_pad|>", "<|image_pad|>" * (int(vis["image_grid_thw"][0].prod()) // merge**2))
        ids = torch.tensor([self.tok(text, add_special_tokens=False)["input_ids"]])
        return dict(input_ids=ids, attention_mask=torch.ones_like(ids), mm_token_type_ids=(ids == self.image_pad).long(),
                    pixel_values=vis["pixel_values"], image_grid_thw=vis["image_grid_thw"])

    @torch.no_grad()
    def predict(self, image: Image.Image, prompt: str) -> torch.Tensor:
        """The 10 waypoints (x forward, y left, metres) for one image and prompt: [10, 2]."""
        inputs = self.inputs(image, prompt)
        model, scale = self.vlm.model, self.settings["coord_scale"]
        out = model(**inputs, use_cache=True)
        cache, rope_delta = out.past_key_values, int(model.rope_deltas.reshape(-1)[0])
        prompt_len = inputs["input_ids"].shape[1]
        token = model.get_input_embeddings()(torch.tensor([[self.waypoint_id]]))
        prev, waypoints = torch.zeros(1, 1, 2), []
        for t in range(NUM_WAYPOINTS):
            pos = torch.full((3, 1, 1), prompt_len + t + rope_delta)
            h = model(inputs_embeds=token + self.head.encode(prev, scale), position_ids=pos, cache=cache,
                      use_cache=True).last_hidden_state
            prev = self.head.decode(h, scale)
            waypoints.append(prev[0, 0])
        return torch.stack(waypoints)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", type=pathlib.Path, nargs="?")
    ap.add_argument("--image", type=pathlib.Path)
    ap.add_argument("--prompt")
    ap.add_argument("--out", type=pathlib.Path)
    ap.add_argument("--fixture", action="store_true", help="write the committed tiny checkpoint's reference")
    a = ap.parse_args()
    if a.fixture:
        a.checkpoint, a.image, a.prompt = FIXTURE / "maxv1", FIXTURE / "image.png", FIXTURE_PROMPT
        a.out = FIXTURE / "maxv1" / "reference.json"
    m = MaxV1(a.checkpoint)
    w = m.predict(Image.open(a.image).convert("RGB"), a.prompt)
    result = {"prompt": a.prompt, "waypoint_id": m.waypoint_id, "prompt_tokens": int(m.inputs(Image.open(a.image).convert("RGB"), a.prompt)["input_ids"].shape[1]),
              "waypoints": [[float(x), float(y)] for x, y in w.tolist()],
              "transformers": __import__("transformers").__version__, "torch": torch.__version__}
    text = json.dumps(result, indent=1)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
