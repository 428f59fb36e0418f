"""The planner's training forward in PyTorch, for the tools/ scripts that time it against
`maxv1 train` (tools/torch_speed.py, tools/qwen3b_bench.py): the image + prompt followed by 10
waypoint placeholders whose embeddings get the encoded previous waypoint (teacher forcing), the
decoder over them, a 2-layer MLP head regressing (x, y) from their hidden states, and the summed
squared L2 loss."""
import torch


def waypoint_head(d, dtype=torch.float32):
    """The encoder of the previous waypoint and the decoder of a hidden state, 2-layer MLPs."""
    mlp = lambda i, o: torch.nn.Sequential(torch.nn.Linear(i, d), torch.nn.GELU(), torch.nn.Linear(d, o))
    return torch.nn.ModuleDict({"enc": mlp(2, d), "dec": mlp(d, 2)}).to(dtype)


def teacher_forced_loss(inner, head, ids, pixel_values, grid, image_pad, target, train_vision=True):
    """`inner`: a Qwen2_5_VLModel; `ids` [b, L] ending in the 10 placeholders; `target` [b, 10, 2]
    in metres. With `train_vision` off the vision tower runs without a graph (frozen)."""
    b = ids.shape[0]
    with torch.set_grad_enabled(train_vision and torch.is_grad_enabled()):
        img = inner.get_image_features(pixel_values, grid)
        img = getattr(img, "pooler_output", img)
        img = torch.cat(list(img) if isinstance(img, (list, tuple)) else [img], 0)
    emb = inner.get_input_embeddings()(ids)
    prev = torch.cat([torch.zeros(b, 1, 2), target[:, :-1]], 1).to(emb.dtype)
    emb = torch.cat([emb[:, :-10], emb[:, -10:] + head["enc"](prev / 10)], 1)
    # With inputs_embeds the image features are merged here, as transformers merges them for ids.
    emb = emb.masked_scatter((ids == image_pad).unsqueeze(-1).expand_as(emb), img.to(emb.dtype))
    pos, _ = inner.get_rope_index(ids, (ids == image_pad).int(), image_grid_thw=grid, attention_mask=torch.ones_like(ids))
    h = inner.language_model(inputs_embeds=emb, position_ids=pos).last_hidden_state
    pred = head["dec"](h[:, -10:]).float() * 10
    return ((pred - target) ** 2).sum(-1).sum(-1).mean()
