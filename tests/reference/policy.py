"""PyTorch reference of the policy for tests/policy.rs.

The GPT is LeRobot's VQ-BeT GPT (`lerobot/policies/vqbet/vqbet_utils.py`: nanoGPT with the
`transformer.{wte,wpe,h.i.{ln_1,attn.c_attn,attn.c_proj,attn.bias,ln_2,mlp.0,mlp.2},ln_f}` and
`lm_head` names, wte a Linear, the tril mask a persistent buffer), re-typed from
../shared/docs/policy.md with its initialisation; around it the token projectors, the
learnable action token and the 3-layer ReLU action head. Writes `policy_<goal>.safetensors`
(the state dict, buffers included) and `policy_<goal>_io.safetensors` (inputs and output).
"""

import argparse
import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file


class CausalSelfAttention(nn.Module):
    def __init__(self, h, n_head, block, dropout):
        super().__init__()
        self.c_attn = nn.Linear(h, 3 * h)
        self.c_proj = nn.Linear(h, h)
        self.attn_dropout = nn.Dropout(dropout)
        self.resid_dropout = nn.Dropout(dropout)
        self.register_buffer("bias", torch.tril(torch.ones(block, block)).view(1, 1, block, block))
        self.n_head, self.h = n_head, h

    def forward(self, x):
        b, t, c = x.size()
        q, k, v = self.c_attn(x).split(self.h, dim=2)
        k = k.view(b, t, self.n_head, c // self.n_head).transpose(1, 2)
        q = q.view(b, t, self.n_head, c // self.n_head).transpose(1, 2)
        v = v.view(b, t, self.n_head, c // self.n_head).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))
        att = att.masked_fill(self.bias[:, :, :t, :t] == 0, float("-inf"))
        att = F.softmax(att, dim=-1)
        self.last_att = att[:, :, -1, :].detach()  # the last token's row: the debugger's view
        att = self.attn_dropout(att)
        y = (att @ v).transpose(1, 2).contiguous().view(b, t, c)
        return self.resid_dropout(self.c_proj(y))


class Block(nn.Module):
    def __init__(self, h, n_head, block, dropout):
        super().__init__()
        self.ln_1 = nn.LayerNorm(h)
        self.attn = CausalSelfAttention(h, n_head, block, dropout)
        self.ln_2 = nn.LayerNorm(h)
        self.mlp = nn.Sequential(nn.Linear(h, 4 * h), nn.GELU(), nn.Linear(4 * h, h), nn.Dropout(dropout))

    def forward(self, x):
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class GPT(nn.Module):
    def __init__(self, d_in, h, d_out, n_layer, n_head, block, dropout):
        super().__init__()
        self.block = block
        self.transformer = nn.ModuleDict(dict(
            wte=nn.Linear(d_in, h), wpe=nn.Embedding(block, h), drop=nn.Dropout(dropout),
            h=nn.ModuleList([Block(h, n_head, block, dropout) for _ in range(n_layer)]), ln_f=nn.LayerNorm(h)))
        self.lm_head = nn.Linear(h, d_out, bias=False)
        self.apply(self._init_weights)
        for pn, p in self.named_parameters():
            if pn.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * n_layer))

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, 0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, 0.0, 0.02)
        elif isinstance(m, nn.LayerNorm):
            nn.init.zeros_(m.bias)
            nn.init.ones_(m.weight)

    def forward(self, x):
        t = x.size(1)
        pos = torch.arange(0, t, dtype=torch.long, device=x.device)
        x = self.transformer.drop(self.transformer.wte(x) + self.transformer.wpe(pos))
        for blk in self.transformer.h:
            x = blk(x)
        return self.lm_head(self.transformer.ln_f(x))


def mlp(dims):
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i + 2 < len(dims):
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


GOAL_DIM = {"none": 0, "2d-exact": 4, "2d-approx": 4, "3d-oracle": 3}


class Policy(nn.Module):
    def __init__(self, goal, visual_tokens=14, visual_dim=256, frames=5, chunk=10, d=256, n_layer=8, n_head=8, hidden=256,
                 mlp_hidden=None):
        super().__init__()
        m = hidden if mlp_hidden is None else mlp_hidden  # slotscope's `mlp_hidden` (the small preset: 128)
        self.goal, self.frames, self.chunk = goal, frames, chunk
        per_frame = visual_tokens + 1 + (goal != "none") + 1
        self.visual_proj = nn.Linear(visual_dim, d)
        self.proprio_mlp = mlp([7, m, d])
        if goal != "none":
            self.goal_mlp = mlp([GOAL_DIM[goal], m, m, d])
        self.action_token = nn.Parameter(torch.randn(1, 1, d))
        self.gpt = GPT(d, hidden, hidden, n_layer, n_head, frames * per_frame, 0.1)
        self.action_head = mlp([hidden, m, m, chunk * 8])

    def forward(self, visual, proprio, goal=None):
        b, t = visual.shape[:2]
        parts = [self.visual_proj(visual), self.proprio_mlp(proprio).unsqueeze(2)]
        if goal is not None:
            parts.append(self.goal_mlp(goal).unsqueeze(2))
        parts.append(self.action_token.unsqueeze(0).expand(b, t, 1, -1))
        tokens = torch.cat(parts, dim=2).reshape(b, -1, parts[0].shape[-1])
        out = self.gpt(tokens)
        return self.action_head(out[:, -1]).view(b, self.chunk, 8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for i, goal in enumerate(["2d-exact", "none", "3d-oracle"]):
        torch.manual_seed(10 + i)
        p = Policy(goal).eval()
        b = 3
        visual = torch.randn(b, 5, 14, 256)
        proprio = torch.randn(b, 5, 7)
        g = torch.rand(b, 5, GOAL_DIM[goal]) if goal != "none" else None
        with torch.no_grad():
            out = p(visual, proprio, g)
        save_file({k: v.contiguous() for k, v in p.state_dict().items()}, os.path.join(args.out, f"policy_{goal}.safetensors"))
        # [B, n_layer, n_head, T]: the current action token's attention in every block.
        attention = torch.stack([blk.attn.last_att for blk in p.gpt.transformer.h], 1)
        io = {"visual": visual, "proprio": proprio, "chunk": out, "attention": attention.contiguous()}
        if g is not None:
            io["goal"] = g
        save_file(io, os.path.join(args.out, f"policy_{goal}_io.safetensors"))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
