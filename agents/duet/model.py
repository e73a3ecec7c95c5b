"""VLN-DUET's dual-scale graph transformer for REVERIE, plus the NOT-FOUND class of VLN-NF.

Chen et al., "Think Global, Act Local: Dual-scale Graph Transformer for Vision-and-Language
Navigation" (CVPR 2022); the model is ``GlocalTextPathNavCMT`` of cshizhe/VLN-DUET
(``map_nav_src/models/vilmodel.py``). Written anew in plain torch; the module tree keeps
DUET's attribute names and shapes, so a VLN-DUET state dict loads into ``DuetModel`` key by key
(``agents.duet.checkpoint``). The parts:

* language: BERT embeddings (``embeddings``) and ``num_l_layers`` BERT layers
  (``lang_encoder``);
* panorama (``img_embeddings``): view features, angle features (sin/cos heading, elevation)
  with box sizes, navigable / non-navigable / object type embeddings, and a pre-norm transformer
  encoder over the views and objects of one viewpoint;
* local branch (``local_encoder``): the current viewpoint's tokens plus a [stop] token, with
  position features relative to the start and to each candidate, through cross-modal layers
  (cross-attention to the text, then self-attention);
* global branch (``global_encoder``): the topological map's nodes (visited nodes: their mean
  panorama embedding; ghost nodes: the mean of the candidate embeddings they were seen as) with
  step and position embeddings, cross-modal layers whose self-attention is biased by a learned
  function of the pairwise graph distance (``sprel_linear``, DUET's graph spatial relations);
* dynamic fusion (``sap_fuse_linear``): a sigmoid weight from both [stop] tokens mixes the
  global and local action scores; a local candidate that is already visited contributes its
  score to every ghost node (DUET's backtracking term);
* heads: ``global_sap_head``, ``local_sap_head`` (navigation), ``og_head`` (object grounding),
  and, new, ``not_found_head``: one more logit, from both [stop] tokens, appended as the last
  class of the fused decision (STOP = FOUND at index 0, map nodes, NOT-FOUND last).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agents.duet.config import ModelConfig

NEG_INF = float("-inf")


def neg_mask(mask: Tensor) -> Tensor:
    """(N, L) bool keep-mask -> (N, 1, 1, L) additive mask (0 kept, -10000 dropped), as BERT."""
    return (1.0 - mask[:, None, None, :].float()) * -10000.0


def seq_mask(lens: Tensor, max_len: int | None = None) -> Tensor:
    """(N,) lengths -> (N, L) bool mask of the first ``len`` positions."""
    n = int(max_len if max_len is not None else (int(lens.max()) if len(lens) else 0))
    return torch.arange(n, device=lens.device)[None, :] < lens[:, None]


def pad_stack(tensors: list[Tensor], length: int | None = None) -> Tensor:
    """Stack (L_i, ...) tensors into (N, L, ...) padded with zeros (keeps the graph for
    autograd)."""
    n = length if length is not None else max(t.size(0) for t in tensors)
    out = []
    for t in tensors:
        if t.size(0) < n:
            t = torch.cat([t, t.new_zeros((n - t.size(0), *t.shape[1:]))], 0)
        out.append(t)
    return torch.stack(out, 0)


# ---- BERT pieces (names as in BERT / VLN-DUET) ----------------------------------------------


class BertEmbeddings(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.word_embeddings = nn.Embedding(c.vocab_size, c.hidden_size, padding_idx=0)
        self.position_embeddings = nn.Embedding(c.max_position_embeddings, c.hidden_size)
        self.token_type_embeddings = nn.Embedding(c.type_vocab_size, c.hidden_size)
        self.LayerNorm = nn.LayerNorm(c.hidden_size, eps=c.layer_norm_eps)
        self.dropout = nn.Dropout(c.hidden_dropout_prob)

    def forward(self, ids: Tensor) -> Tensor:
        pos = torch.arange(ids.size(1), device=ids.device)[None, :]
        x = (self.word_embeddings(ids) + self.position_embeddings(pos)
             + self.token_type_embeddings(torch.zeros_like(ids)))
        return self.dropout(self.LayerNorm(x))


class _Heads(nn.Module):
    """Query/key/value projections of multi-head attention (BERT's ``self`` / ``att``)."""

    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.heads = c.num_attention_heads
        self.query = nn.Linear(c.hidden_size, c.hidden_size)
        self.key = nn.Linear(c.hidden_size, c.hidden_size)
        self.value = nn.Linear(c.hidden_size, c.hidden_size)
        self.dropout = nn.Dropout(c.attention_probs_dropout_prob)

    def _split(self, x: Tensor) -> Tensor:
        n, length, d = x.shape
        return x.view(n, length, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x: Tensor, ctx: Tensor, bias: Tensor) -> Tensor:
        q, k, v = self._split(self.query(x)), self._split(self.key(ctx)), self._split(self.value(ctx))
        scores = q @ k.transpose(-1, -2) / math.sqrt(q.size(-1)) + bias
        probs = self.dropout(torch.softmax(scores, -1))
        out = (probs @ v).transpose(1, 2)
        return out.reshape(x.size(0), x.size(1), -1)


class _AddNorm(nn.Module):
    """dense -> dropout -> LayerNorm(residual + .) (BERT's SelfOutput / Output)."""

    def __init__(self, c: ModelConfig, d_in: int | None = None) -> None:
        super().__init__()
        self.dense = nn.Linear(d_in or c.hidden_size, c.hidden_size)
        self.LayerNorm = nn.LayerNorm(c.hidden_size, eps=c.layer_norm_eps)
        self.dropout = nn.Dropout(c.hidden_dropout_prob)

    def forward(self, x: Tensor, residual: Tensor) -> Tensor:
        return self.LayerNorm(self.dropout(self.dense(x)) + residual)


class BertAttention(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.self = _Heads(c)
        self.output = _AddNorm(c)

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        return self.output(self.self(x, x, bias), x)


class BertXAttention(nn.Module):
    """Cross-attention from ``x`` to a context (DUET's ``visual_attention``)."""

    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.att = _Heads(c)
        self.output = _AddNorm(c)

    def forward(self, x: Tensor, ctx: Tensor, ctx_bias: Tensor) -> Tensor:
        return self.output(self.att(x, ctx, ctx_bias), x)


class _Intermediate(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.dense = nn.Linear(c.hidden_size, c.intermediate_size)

    def forward(self, x: Tensor) -> Tensor:
        return F.gelu(self.dense(x))


class BertLayer(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.attention = BertAttention(c)
        self.intermediate = _Intermediate(c)
        self.output = _AddNorm(c, c.intermediate_size)

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        a = self.attention(x, bias)
        return self.output(self.intermediate(a), a)


class LanguageEncoder(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.layer = nn.ModuleList(BertLayer(c) for _ in range(c.num_l_layers))

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        bias = neg_mask(mask)
        for layer in self.layer:
            x = layer(x, bias)
        return x


class GraphLXRTXLayer(nn.Module):
    """One cross-modal layer: visual tokens attend to the text, then to each other (with the
    graph's spatial bias when given), then a feed-forward block."""

    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.visn_self_att = BertAttention(c)
        self.visn_inter = _Intermediate(c)
        self.visn_output = _AddNorm(c, c.intermediate_size)
        self.visual_attention = BertXAttention(c)

    def forward(self, txt: Tensor, txt_bias: Tensor, img: Tensor, img_bias: Tensor) -> Tensor:
        x = self.visual_attention(img, txt, txt_bias)
        x = self.visn_self_att(x, img_bias)
        return self.visn_output(self.visn_inter(x), x)


class CrossmodalEncoder(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.x_layers = nn.ModuleList(GraphLXRTXLayer(c) for _ in range(c.num_x_layers))

    def forward(self, txt: Tensor, txt_mask: Tensor, img: Tensor, img_mask: Tensor,
                graph_bias: Tensor | None = None) -> Tensor:
        txt_bias = neg_mask(txt_mask)
        img_bias = neg_mask(img_mask)
        if graph_bias is not None:
            img_bias = img_bias + graph_bias
        for layer in self.x_layers:
            img = layer(txt, txt_bias, img, img_bias)
        return img


# ---- panorama -------------------------------------------------------------------------------


class PanoLayer(nn.Module):
    """A pre-norm transformer encoder layer (DETR's, which DUET's panorama encoder uses):
    x + SA(LN(x)), then x + FFN(LN(x))."""

    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        d = c.hidden_size
        self.self_attn = nn.MultiheadAttention(d, c.num_attention_heads,
                                               dropout=c.hidden_dropout_prob, batch_first=True)
        self.linear1 = nn.Linear(d, c.intermediate_size)
        self.linear2 = nn.Linear(c.intermediate_size, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(c.hidden_dropout_prob)
        self.dropout1 = nn.Dropout(c.hidden_dropout_prob)
        self.dropout2 = nn.Dropout(c.hidden_dropout_prob)

    def forward(self, x: Tensor, pad: Tensor) -> Tensor:
        h = self.norm1(x)
        h = self.self_attn(h, h, h, key_padding_mask=pad, need_weights=False)[0]
        x = x + self.dropout1(h)
        h = self.linear2(self.dropout(F.gelu(self.linear1(self.norm2(x)))))
        return x + self.dropout2(h)


class PanoEncoder(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(PanoLayer(c) for _ in range(c.num_pano_layers))
        self.norm = nn.LayerNorm(c.hidden_size, eps=1e-12)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        pad = ~mask
        for layer in self.layers:
            x = layer(x, pad)
        return self.norm(x)


class ImageEmbeddings(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        d = c.hidden_size
        self.img_linear = nn.Linear(c.image_feat_size, d)
        self.img_layer_norm = nn.LayerNorm(d, eps=1e-12)
        self.loc_linear = nn.Linear(c.angle_feat_size + 3, d)
        self.loc_layer_norm = nn.LayerNorm(d, eps=1e-12)
        # Objects share the view projection when their features are the same kind (DUET).
        self.obj_linear: nn.Linear | None = None
        self.obj_layer_norm: nn.LayerNorm | None = None
        if c.obj_feat_size > 0 and c.obj_feat_size != c.image_feat_size:
            self.obj_linear = nn.Linear(c.obj_feat_size, d)
            self.obj_layer_norm = nn.LayerNorm(d, eps=1e-12)
        self.nav_type_embedding = nn.Embedding(3, d)  # 0 view, 1 navigable view, 2 object
        self.layer_norm = nn.LayerNorm(d, eps=1e-12)
        self.dropout = nn.Dropout(c.hidden_dropout_prob)
        self.pano_encoder = PanoEncoder(c) if c.num_pano_layers > 0 else None


class ClsPrediction(nn.Module):
    """Linear -> ReLU -> LayerNorm -> Linear(1): one score per token."""

    def __init__(self, hidden: int, d_in: int | None = None) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in or hidden, hidden), nn.ReLU(),
                                 nn.LayerNorm(hidden, eps=1e-12), nn.Linear(hidden, 1))

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.net(x)
        return out


class LocalVPEncoder(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.vp_pos_embeddings = nn.Sequential(
            nn.Linear(c.angle_feat_size * 2 + 6, c.hidden_size),
            nn.LayerNorm(c.hidden_size, eps=1e-12))
        self.encoder = CrossmodalEncoder(c)


class GlobalMapEncoder(nn.Module):
    def __init__(self, c: ModelConfig) -> None:
        super().__init__()
        self.gmap_pos_embeddings = nn.Sequential(
            nn.Linear(c.angle_feat_size + 3, c.hidden_size),
            nn.LayerNorm(c.hidden_size, eps=1e-12))
        self.gmap_step_embeddings = nn.Embedding(c.max_action_steps, c.hidden_size)
        self.encoder = CrossmodalEncoder(c)
        self.sprel_linear = nn.Linear(1, 1) if c.graph_sprels else None


# ---- inputs and outputs of one navigation step ----------------------------------------------


@dataclass
class PanoInputs:
    """One viewpoint's tokens per episode of a batch (N episodes).

    view_fts: (N, V, image_feat_size); obj_fts: (N, O, obj_feat_size) or None;
    loc_fts: (N, V+O, angle+3) (views first, then objects, per row: its own views then objects);
    nav_types: (N, V+O) long (0 view, 1 navigable candidate view, 2 object);
    view_lens, obj_lens: (N,) long.
    """

    view_fts: Tensor
    obj_fts: Tensor | None
    loc_fts: Tensor
    nav_types: Tensor
    view_lens: Tensor
    obj_lens: Tensor


@dataclass
class NavInputs:
    """One decision step of N episodes.

    txt_embeds (N, T, H), txt_masks (N, T).
    gmap_img_embeds (N, G, H): [stop] (zeros) then the map's nodes; gmap_step_ids (N, G);
    gmap_pos_fts (N, G, angle+3); gmap_masks (N, G); gmap_pair_dists (N, G, G): path lengths
    in metres, not normalised (VLN-DUET feeds them so too);
    gmap_visited_masks (N, G) (visited nodes are not actions).
    vp_img_embeds (N, L, H): [stop] then the panorama tokens; vp_pos_fts (N, L, 2*angle+6);
    vp_masks, vp_nav_masks, vp_obj_masks (N, L).
    gmap_local_index (N, G) long: for each map node, the local token that moves to it (>= 1),
        -1 for a ghost node no local token reaches (it gets the backtracking term), -2 for the
        [stop] token, visited nodes and padding. vp_cand_visited (N, L): local candidate tokens
        whose node is already visited (their scores form the backtracking term).
    """

    txt_embeds: Tensor
    txt_masks: Tensor
    gmap_img_embeds: Tensor
    gmap_step_ids: Tensor
    gmap_pos_fts: Tensor
    gmap_masks: Tensor
    gmap_pair_dists: Tensor
    gmap_visited_masks: Tensor
    vp_img_embeds: Tensor
    vp_pos_fts: Tensor
    vp_masks: Tensor
    vp_nav_masks: Tensor
    vp_obj_masks: Tensor
    gmap_local_index: Tensor
    vp_cand_visited: Tensor


@dataclass
class NavOutputs:
    """global_logits (N, G), local_logits (N, L), fused_logits (N, G) -- or (N, G + 1) with
    NOT-FOUND as the last column --, obj_logits (N, L) (-inf off objects), fuse_weights (N, 1)."""

    gmap_embeds: Tensor
    vp_embeds: Tensor
    global_logits: Tensor
    local_logits: Tensor
    fused_logits: Tensor
    obj_logits: Tensor
    fuse_weights: Tensor


class DuetModel(nn.Module):
    """GlocalTextPathNavCMT with the NOT-FOUND class (see the module docstring)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.embeddings = BertEmbeddings(c)
        self.lang_encoder = LanguageEncoder(c)
        self.img_embeddings = ImageEmbeddings(c)
        self.local_encoder = LocalVPEncoder(c)
        self.global_encoder = GlobalMapEncoder(c)
        self.global_sap_head = ClsPrediction(c.hidden_size)
        self.local_sap_head = ClsPrediction(c.hidden_size)
        self.sap_fuse_linear = (ClsPrediction(c.hidden_size, 2 * c.hidden_size)
                                if c.glocal_fuse else None)
        self.og_head = ClsPrediction(c.hidden_size) if c.obj_feat_size > 0 else None
        self.not_found_head = (ClsPrediction(c.hidden_size, 2 * c.hidden_size)
                               if c.not_found else None)
        self.drop_env = nn.Dropout(c.feat_dropout)
        self.apply(self._init_weights)

    def _init_weights(self, m: nn.Module) -> None:
        # BERT's initialisation (as BertPreTrainedModel.init_weights does for DUET).
        if isinstance(m, nn.Linear | nn.Embedding):
            m.weight.data.normal_(0.0, self.config.initializer_range)
            if isinstance(m, nn.Linear) and m.bias is not None:
                m.bias.data.zero_()
            if isinstance(m, nn.Embedding) and m.padding_idx is not None:
                m.weight.data[m.padding_idx].zero_()
        elif isinstance(m, nn.LayerNorm):
            m.weight.data.fill_(1.0)
            m.bias.data.zero_()

    # ---- the three passes ------------------------------------------------------------------
    def forward_text(self, txt_ids: Tensor, txt_masks: Tensor) -> Tensor:
        return self.lang_encoder(self.embeddings(txt_ids), txt_masks)

    def forward_panorama(self, p: PanoInputs) -> tuple[Tensor, Tensor]:
        """Tokens of one viewpoint per episode -> (N, V+O, H) embeddings and their mask."""
        ie = self.img_embeddings
        view = ie.img_layer_norm(ie.img_linear(self.drop_env(p.view_fts)))
        lens = p.view_lens
        if p.obj_fts is not None and self.og_head is not None:
            of = self.drop_env(p.obj_fts)
            if ie.obj_linear is not None and ie.obj_layer_norm is not None:
                obj = ie.obj_layer_norm(ie.obj_linear(of))
            else:
                obj = ie.img_layer_norm(ie.img_linear(of))
            rows = [torch.cat([v[:int(nv)], o[:int(no)]], 0)
                    for v, o, nv, no in zip(view, obj, p.view_lens, p.obj_lens, strict=True)]
            lens = p.view_lens + p.obj_lens
            img = pad_stack(rows, p.loc_fts.size(1))
        else:
            img = view
        x = (img + ie.loc_layer_norm(ie.loc_linear(p.loc_fts)) + ie.nav_type_embedding(p.nav_types)
             + self.embeddings.token_type_embeddings.weight[1])
        x = ie.dropout(ie.layer_norm(x))
        mask = seq_mask(lens, x.size(1))
        if ie.pano_encoder is not None:
            x = ie.pano_encoder(x, mask)
        return x, mask

    def forward_navigation(self, b: NavInputs) -> NavOutputs:
        ge, le = self.global_encoder, self.local_encoder
        # global branch
        g = b.gmap_img_embeds + ge.gmap_step_embeddings(b.gmap_step_ids) + \
            ge.gmap_pos_embeddings(b.gmap_pos_fts)
        graph_bias = None
        if ge.sprel_linear is not None:
            graph_bias = ge.sprel_linear(b.gmap_pair_dists.unsqueeze(3)).squeeze(3).unsqueeze(1)
        g = ge.encoder(b.txt_embeds, b.txt_masks, g, b.gmap_masks, graph_bias)
        # local branch
        v = b.vp_img_embeds + le.vp_pos_embeddings(b.vp_pos_fts)
        v = le.encoder(b.txt_embeds, b.txt_masks, v, b.vp_masks)

        stops = torch.cat([g[:, 0], v[:, 0]], 1)
        if self.sap_fuse_linear is not None:
            w = torch.sigmoid(self.sap_fuse_linear(stops))
        else:
            w = torch.full((g.size(0), 1), 0.5, dtype=g.dtype, device=g.device)
        glob = self.global_sap_head(g).squeeze(2) * w
        glob = glob.masked_fill(b.gmap_visited_masks | ~b.gmap_masks, NEG_INF)
        loc = self.local_sap_head(v).squeeze(2) * (1 - w)
        loc = loc.masked_fill(~b.vp_nav_masks, NEG_INF)

        # fusion: stop + stop; a ghost node gets the local score of the candidate that reaches
        # it, or else the summed scores of the local candidates that go back to visited nodes.
        backtrack = torch.where(b.vp_cand_visited, loc, torch.zeros_like(loc)).sum(1, keepdim=True)
        idx = b.gmap_local_index.clamp(min=0)
        reached = torch.gather(loc, 1, idx)
        add = torch.where(b.gmap_local_index >= 0, reached,
                          torch.where(b.gmap_local_index == -1, backtrack.expand_as(glob),
                                      torch.zeros_like(glob)))
        add[:, 0] = loc[:, 0]
        fused = glob + add
        if self.not_found_head is not None:
            fused = torch.cat([fused, self.not_found_head(stops)], 1)

        if self.og_head is not None:
            obj = self.og_head(v).squeeze(2).masked_fill(~b.vp_obj_masks, NEG_INF)
        else:
            obj = torch.full_like(loc, NEG_INF)
        return NavOutputs(gmap_embeds=g, vp_embeds=v, global_logits=glob, local_logits=loc,
                          fused_logits=fused, obj_logits=obj, fuse_weights=w)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
