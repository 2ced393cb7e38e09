"""oxemix's trainer model (crates/train/src/model.rs) written again in PyTorch, layer for layer.

Two uses:
- `check_train_torch.py` loads the Rust model's parameters and a batch, and compares the losses
  and every parameter's gradient with what candle computed (tests/torch_reference.rs);
- `bench/train_torch.py` times training steps of the same model against `oxemix bench train`.

Parameter names are the Rust ones, so a safetensors file of either side loads into the other.
"""

import math

import torch
import torch.nn.functional as F

CHUNK, ACTION_DIM = 16, 14
PAD, BOS, EOS, VOCAB = 256, 257, 258, 259
BLOCKED = -1e9


def sincos(t, dim, max_period):
    """[cos(t f_i) | sin(t f_i)], f_i = max_period^(-i/half); computed in float64 as the Rust side."""
    half = dim // 2
    freqs = max_period ** (-torch.arange(half, dtype=torch.float64) / half)
    a = t.to(torch.float64)[:, None] * freqs[None, :]
    return torch.cat([torch.cos(a.float()), torch.sin(a.float())], dim=1)


class Model(torch.nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, hidden = cfg["dim"], cfg["dim"] * cfg["mlp_ratio"]
        # The context's own width; its attention runs at the expert's width d.
        dc = cfg.get("context_dim", d)
        chidden = dc * cfg["mlp_ratio"]
        P = {}

        def lin(name, fan_in, fan_out, bias=True):
            a = math.sqrt(6.0 / (fan_in + fan_out))
            P[f"{name}.weight"] = torch.empty(fan_out, fan_in).uniform_(-a, a)
            if bias:
                P[f"{name}.bias"] = torch.zeros(fan_out)

        def mlp(name, i, h, o):
            lin(f"{name}.fc1", i, h)
            lin(f"{name}.fc2", h, o)

        def ln(name, width=d):
            P[f"{name}.weight"] = torch.ones(width)
            P[f"{name}.bias"] = torch.zeros(width)

        lang, lat = cfg["paradigm"] in ("lpi", "lwpi"), cfg["paradigm"] in ("wpi", "lwpi")
        reads = lat or cfg.get("current_latent", False)
        self.n_image = (cfg["image_size"] // cfg["patch"]) ** 2
        P["context.byte_embed"] = torch.randn(VOCAB, dc) * 0.02
        P["context.text_pos"] = torch.randn(cfg["text_len"], dc) * 0.02
        if lang:
            P["context.description_pos"] = torch.randn(cfg["description_len"], dc) * 0.02
        lin("context.image_in", 3 * cfg["patch"] ** 2, dc)
        P["context.image_pos"] = torch.randn(self.n_image, dc) * 0.02
        # Without the language head the last shared block is keys and values only.
        self.n_context = cfg["context_depth"] if lang else cfg["depth"]
        for i in range(self.n_context):
            n = f"context.block{i}"
            ln(f"{n}.norm1", dc)
            lin(f"{n}.qkv", dc, 3 * d)
            if lang or i + 1 < self.n_context:
                lin(f"{n}.proj", d, dc)
                ln(f"{n}.norm2", dc)
                mlp(f"{n}.mlp", dc, chidden, dc)
        if lang:
            ln("context.norm", dc)
        mlp("expert.time_mlp", 256, d, d)
        lin("expert.action_in", ACTION_DIM, d)
        mlp("expert.action_mix", 2 * d, d, d)
        P["expert.action_pos"] = torch.randn(CHUNK, d) * 0.02
        if reads:
            mlp("expert.latent_in", cfg["latent_dim"], d, d)
            P["expert.latent_pos"] = torch.randn(cfg["latent_tokens"], d) * 0.02
        for i in range(cfg["depth"]):
            n = f"expert.block{i}"
            P[f"{n}.adaln.weight"] = torch.randn(6 * d, d) * 0.02
            P[f"{n}.adaln.bias"] = torch.zeros(6 * d)
            lin(f"{n}.q", d, d)
            lin(f"{n}.kv", d, 2 * d)
            lin(f"{n}.proj", d, d)
            mlp(f"{n}.mlp", d, hidden, d)
        P["expert.final_adaln.weight"] = torch.randn(2 * d, d) * 0.02
        P["expert.final_adaln.bias"] = torch.zeros(2 * d)
        mlp("expert.action_out", d, max(d, 64), ACTION_DIM)
        if lat:
            mlp("expert.latent_out", d, max(d, 64), cfg["latent_dim"])
        # Dots are not allowed in parameter names: keep a name map.
        self.p = torch.nn.ParameterDict({k.replace(".", "__"): torch.nn.Parameter(v) for k, v in P.items()})
        self.lang, self.lat, self.reads = lang, lat, reads

    def w(self, name):
        return self.p[name.replace(".", "__")]

    def named(self):
        return {k.replace("__", "."): v for k, v in self.p.items()}

    def lin(self, name, x):
        b = f"{name}.bias".replace(".", "__")
        return F.linear(x, self.w(f"{name}.weight"), self.p[b] if b in self.p else None)

    def mlp(self, name, x, act=F.gelu):
        return self.lin(f"{name}.fc2", act(self.lin(f"{name}.fc1", x)))

    def ln(self, x, name=None):
        y = F.layer_norm(x, (x.shape[-1],), eps=1e-6)
        return y if name is None else y * self.w(f"{name}.weight") + self.w(f"{name}.bias")

    def attention(self, q, k, v, mask):
        b, lq, d = q.shape
        h = self.cfg["heads"]
        hd = d // h
        split = lambda x: x.reshape(b, x.shape[1], h, hd).transpose(1, 2)
        q, k, v = split(q), split(k), split(v)
        s = q @ k.transpose(2, 3) / math.sqrt(hd) + mask
        return (torch.softmax(s, dim=-1) @ v).transpose(1, 2).reshape(b, lq, d)

    def encode_context(self, text, image, description=None):
        """Returns the keys and values of the context positions at each shared layer, the key
        mask and the description states."""
        cfg, d = self.cfg, self.cfg["dim"]
        b, lt = text.shape
        lc = lt + self.n_image
        parts = [self.w("context.byte_embed")[text] + self.w("context.text_pos"),
                 self.lin("context.image_in", image) + self.w("context.image_pos")]
        ld = 0
        if description is not None and self.lang:
            ld = description.shape[1]
            parts.append(self.w("context.byte_embed")[description] + self.w("context.description_pos"))
        x = torch.cat(parts, 1)
        l = lc + ld
        q = torch.arange(l)[:, None]
        k = torch.arange(l)[None, :]
        blocked = ((k >= lc) & ((q < lc) | (k > q)))[None].expand(b, l, l).clone()
        pad = torch.zeros(b, l, dtype=torch.bool)
        pad[:, :lt] = text == PAD
        blocked |= pad[:, None, :]
        mask = torch.where(blocked, BLOCKED, 0.0)[:, None]
        layers = []
        for i in range(self.n_context):
            n = f"context.block{i}"
            h = self.ln(x, f"{n}.norm1")
            qkv = self.lin(f"{n}.qkv", h)
            k, v = qkv[..., d:2 * d], qkv[..., 2 * d:]
            if i < cfg["depth"]:
                layers.append((k[:, :lc], v[:, :lc]))
            if f"{n}.proj.weight".replace(".", "__") not in self.p:
                break
            x = x + self.lin(f"{n}.proj", self.attention(qkv[..., :d], k, v, mask))
            x = x + self.mlp(f"{n}.mlp", self.ln(x, f"{n}.norm2"))
        key_mask = torch.where(pad[:, :lc], BLOCKED, 0.0)[:, None, None, :]
        desc = self.ln(x[:, lc:], "context.norm") if ld else None
        return layers, key_mask, desc

    def expert(self, ctx, key_mask, z_cur, x_t, t, r):
        """ctx, key_mask and z_cur are per sample; x_t and t per row (r rows a sample)."""
        cfg, d = self.cfg, self.cfg["dim"]
        n = t.shape[0]
        c = F.silu(self.mlp("expert.time_mlp", sincos(t, 256, 10000.0)))
        tb = sincos(torch.floor(t * 1000.0), d, 10000.0)[:, None, :].expand(n, CHUNK, d)
        a = torch.cat([self.lin("expert.action_in", x_t), tb], 2)
        a = F.silu(self.mlp("expert.action_mix", a)) + self.w("expert.action_pos")
        nl = cfg["latent_tokens"] if self.reads else 0
        rep = lambda y: y.repeat_interleave(r, 0)
        x = torch.cat([rep(self.mlp("expert.latent_in", z_cur) + self.w("expert.latent_pos")), a], 1) if nl else a
        le = nl + CHUNK
        own = torch.zeros(le, le)
        own[:nl, nl:] = BLOCKED
        lc = key_mask.shape[3]
        mask = torch.cat([rep(key_mask).expand(n, 1, le, lc), own[None, None].expand(n, 1, le, le)], 3)
        for i in range(cfg["depth"]):
            nm = f"expert.block{i}"
            m = self.lin(f"{nm}.adaln", c)[:, None, :]
            ch = lambda j: m[..., j * d:(j + 1) * d]
            h = self.ln(x) * (1 + ch(1)) + ch(0)
            kv = self.lin(f"{nm}.kv", h)
            k_ctx, v_ctx = ctx[i]
            k = torch.cat([rep(k_ctx), kv[..., :d]], 1)
            v = torch.cat([rep(v_ctx), kv[..., d:]], 1)
            att = self.attention(self.lin(f"{nm}.q", h), k, v, mask)
            x = x + self.lin(f"{nm}.proj", att) * ch(2)
            h = self.ln(x) * (1 + ch(4)) + ch(3)
            x = x + self.mlp(f"{nm}.mlp", h) * ch(5)
        m = self.lin("expert.final_adaln", c)[:, None, :]
        x = self.ln(x) * (1 + m[..., d:]) + m[..., :d]
        v = self.mlp("expert.action_out", x[:, nl:], act=F.relu)
        z = self.mlp("expert.latent_out", x[:, :nl]) if self.lat else None
        return v, z

    def language_loss(self, states, description):
        b, ld = description.shape
        logits = states.reshape(b * ld, -1) @ self.w("context.byte_embed").t()
        logp = torch.log_softmax(logits, -1)
        nxt = torch.cat([description[:, 1:], torch.full((b, 1), PAD)], 1)
        target = torch.where(nxt == PAD, EOS, nxt)
        target = torch.where(description == PAD, PAD, target).reshape(-1)
        valid = (target != PAD).float()
        picked = logp.gather(1, torch.where(target == PAD, 0, target)[:, None])[:, 0]
        return -(picked * valid).sum() / valid.sum().clamp(min=1.0)

    def losses(self, batch, w_action, w_latent, w_language):
        cfg = self.cfg
        r = int(batch["replicas"])
        lang = self.lang and w_language > 0
        ctx, key_mask, desc = self.encode_context(batch["text"], batch["image"], batch["description"] if lang else None)
        language = self.language_loss(desc, batch["description"]) if desc is not None else None
        rep = lambda x: x.repeat_interleave(r, 0)
        a, mask = rep(batch["actions"]), rep(batch["mask"])
        eps, t = batch["noise"], batch["t"]
        tt = t[:, None, None]
        x_t = eps * (1 - tt) + a * tt
        v, z = self.expert(ctx, key_mask, batch["z_cur"] if self.reads else None, x_t, t, r)
        action = ((v - (a - eps)) ** 2 * mask).sum() / mask.sum().clamp(min=1.0)
        total = w_action * action
        latent = None
        if z is not None:
            has = rep(batch["has_future"])[:, None, None]
            count = batch["has_future"].sum() * r * cfg["latent_tokens"] * cfg["latent_dim"]
            latent = ((z - rep(batch["z_fut"])) ** 2 * has).sum() / count.clamp(min=1.0)
            total = total + w_latent * latent
        if language is not None:
            total = total + w_language * language
        return total, action, latent, language
