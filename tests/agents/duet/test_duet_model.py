"""DUET's model and navigation step on hand-built graphs: token layout, masks of each branch,
the fusion and backtracking term, the graph-distance bias, the NOT-FOUND class, and the
parameter tree (VLN-DUET's key names and shapes, the full reverie-base set on the meta device).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents.duet.config import MODEL_CONFIGS, ModelConfig, model_config
from agents.duet.features import angle_features, encode_instruction, vp_tokens
from agents.duet.model import DuetModel, parameter_count
from agents.duet.policy import EpisodeState, Navigator, TopoMap, read_decision
from cache.perception.proposals import Proposal
from cache.perception.types import Detection, ViewpointPerception
from harness.runtime.env import Candidate, Observation

TINY = ModelConfig(hidden_size=16, num_attention_heads=2, intermediate_size=32, num_l_layers=1,
                   num_pano_layers=1, num_x_layers=1, max_position_embeddings=64,
                   image_feat_size=8, obj_feat_size=8, hidden_dropout_prob=0.0,
                   attention_probs_dropout_prob=0.0, feat_dropout=0.0)

# A hand-built house: a - b - c in a line (1 m apart along +y), b - d to the east (+x).
POS = {"a": (0.0, 0.0, 1.5), "b": (0.0, 1.0, 1.5), "c": (0.0, 2.0, 1.5), "d": (1.0, 1.0, 1.5)}
EDGES = {"a": ("b",), "b": ("a", "c", "d"), "c": ("b",), "d": ("b",)}


def perception(vp: str, objects: tuple[tuple[str, str, int], ...] = ()) -> ViewpointPerception:
    rng = np.random.default_rng(abs(hash(vp)) % 2 ** 32)
    box = (300.0, 220.0, 40.0, 40.0)
    dets = tuple(Detection(view=v, label=lab, score=0.9, box=box) for lab, _, v in objects)
    props = tuple(Proposal(oid, v, box) for _, oid, v in objects if oid is not None)
    return ViewpointPerception(scan="s", viewpoint=vp, backend="sim", captions=None,
                               detections=dets, proposals=props,
                               labels=frozenset(d.label for d in dets),
                               masks=None, free=None,
                               features=rng.standard_normal((36, 8)).astype(np.float32))


def observe(vp: str, heading: float = 0.0, step: int = 0,
            objects: tuple[tuple[str, str, int], ...] = ()) -> Observation:
    from harness.world.geometry import relative_heading_elevation

    cands = []
    for nb in EDGES[vp]:
        h, e, d = relative_heading_elevation(POS[vp], POS[nb], heading)
        cands.append(Candidate(nb, h, e, d))
    return Observation(handle="x", instruction="go to the chair", scan="s", viewpoint=vp,
                       heading=heading, step=step, steps_left=40 - step,
                       candidates=tuple(cands), perception=perception(vp, objects))


def positions(vp: str) -> dict[str, tuple[float, float, float]]:
    return {v: POS[v] for v in (vp, *EDGES[vp])}


def navigator() -> Navigator:
    torch.manual_seed(0)
    return Navigator(DuetModel(TINY).eval(), max_objects=5)


def test_angle_features_repeat_sin_cos() -> None:
    a = angle_features(np.array([0.0, math.pi / 2]), np.array([0.0, -math.pi / 6]), 8)
    assert a.shape == (2, 8)
    np.testing.assert_allclose(a[1, :4], [1.0, 0.0, -0.5, math.cos(math.pi / 6)], atol=1e-6)
    np.testing.assert_allclose(a[:, :4], a[:, 4:])


def test_tokens_candidates_first_then_unused_views_then_objects() -> None:
    obs = observe("b", objects=(("chair", "7", 13), ("chair", "7", 14), ("lamp", "9", 2)))
    t = vp_tokens(obs, image_feat_size=8, obj_feat_size=8, angle_feat_size=4, max_objects=5)
    # b sees a (behind, heading pi), c (ahead, 0) and d (right, pi/2): three distinct views
    assert t.cand_vpids == ("a", "c", "d")
    assert t.n_views == 3 + 33
    np.testing.assert_allclose(t.view_loc[:, 4:], 1.0)  # DUET's [1, 1, 1] box of a view
    c_ahead = t.cand_vpids.index("c")
    np.testing.assert_allclose(t.view_loc[c_ahead, :4], [0.0, 1.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_array_equal(t.view_fts[c_ahead], obs.perception.features[12])  # type: ignore[union-attr]
    # one token per proposal object (labelled by its best matched detection), best first
    assert t.obj_ids == ("7", "9") and t.obj_labels == ("chair", "lamp")
    np.testing.assert_allclose(t.obj_loc[0, 4:], [40 / 480, 40 / 640, 40 * 40 / (480 * 640)])


def test_tokens_refuse_another_feature_dimension() -> None:
    from agents.duet.features import FeatureError

    with pytest.raises(FeatureError, match=r"\(36, 8\), the model reads \(36, 768\)"):
        vp_tokens(observe("a"), image_feat_size=768, obj_feat_size=768, angle_feat_size=4,
                  max_objects=5)


def test_instruction_ids_are_bert_uncased() -> None:
    ids = encode_instruction("Go to the kitchen")
    assert ids[0] == 101 and ids[-1] == 102 and 1996 in ids  # [CLS] ... the ... [SEP]
    assert len(encode_instruction("word " * 400, max_len=20)) == 20


def _step(nav: Navigator, st: EpisodeState, obs: Observation):  # type: ignore[no-untyped-def]
    st.obs = obs
    txt, mask = nav.encode_text([st])
    with torch.no_grad():
        return nav.step([st], txt, mask, [positions(obs.viewpoint)])


def test_branch_masks_and_fusion_on_a_hand_built_map() -> None:
    nav = navigator()
    st = EpisodeState("x", encode_instruction("go to the chair"), TopoMap("a"), observe("a"))
    r0 = _step(nav, st, observe("a"))
    assert r0.gmap_vpids[0] == [None, "a", "b"]
    st.t = 1
    res = _step(nav, st, observe("b", step=1, objects=(("chair", "7", 13),)))
    vpids = res.gmap_vpids[0]
    assert vpids == [None, "a", "b", "c", "d"]
    inp, out = res.inputs, res.outs
    assert inp.gmap_visited_masks[0].tolist() == [False, True, True, False, False]
    assert inp.gmap_step_ids[0].tolist() == [0, 1, 2, 0, 0]
    # pairwise graph distances over known edges (the global branch's spatial relations)
    d = inp.gmap_pair_dists[0]
    assert torch.equal(d, d.T) and float(d[1, 3]) == pytest.approx(2.0)
    assert float(d[3, 4]) == pytest.approx(2.0) and float(d[2, 4]) == pytest.approx(1.0)
    # local branch: [stop] + 3 candidates + 33 views + 1 object
    n_tok = 1 + 36 + 1
    assert inp.vp_masks.shape == (1, n_tok) and bool(inp.vp_masks[0].all())
    assert inp.vp_nav_masks[0, :4].all() and not inp.vp_nav_masks[0, 4:].any()
    assert inp.vp_obj_masks[0].nonzero().flatten().tolist() == [n_tok - 1]
    assert torch.isinf(out.obj_logits[0, :-1]).all() and torch.isfinite(out.obj_logits[0, -1])
    # fused: visited nodes are no action; c and d get their local candidate's score
    fused = out.fused_logits[0]
    assert fused.shape == (len(vpids) + 1,)  # + NOT-FOUND
    assert torch.isinf(fused[1]) and torch.isinf(fused[2])
    cands = res.tokens[0].cand_vpids
    for j, vp in ((3, "c"), (4, "d")):
        local = out.local_logits[0, 1 + cands.index(vp)]
        assert float(fused[j]) == pytest.approx(float(out.global_logits[0, j] + local), abs=1e-5)
    assert float(fused[0]) == pytest.approx(float(out.global_logits[0, 0]
                                                  + out.local_logits[0, 0]), abs=1e-5)
    w = float(out.fuse_weights[0, 0])
    assert 0.0 < w < 1.0


def test_the_fusion_weight_scales_the_global_branch_and_its_complement_the_local() -> None:
    """VLN-DUET's dynamic fusion: w = sigmoid(fuse([global stop; local stop])) multiplies the
    global head's scores and 1 - w the local head's, worked out here from the model's own
    heads and embeddings (a swap of w and 1 - w fails: w is far from 0.5 here)."""
    nav = navigator()
    m = nav.model
    with torch.no_grad():
        m.sap_fuse_linear.net[-1].bias.fill_(2.0)  # w near 0.88: a swap cannot hide
    st = EpisodeState("x", encode_instruction("go to the chair"), TopoMap("a"), observe("a"))
    _step(nav, st, observe("a"))
    st.t = 1
    out = _step(nav, st, observe("b", step=1)).outs
    g, v = out.gmap_embeds, out.vp_embeds
    with torch.no_grad():
        w = torch.sigmoid(m.sap_fuse_linear(torch.cat([g[:, 0], v[:, 0]], 1)))
        glob = m.global_sap_head(g).squeeze(2) * w
        loc = m.local_sap_head(v).squeeze(2) * (1 - w)
    assert abs(float(w[0, 0]) - 0.5) > 0.3
    assert torch.allclose(out.fuse_weights, w)
    fin_g, fin_l = torch.isfinite(out.global_logits), torch.isfinite(out.local_logits)
    assert fin_g.any() and fin_l.any()
    assert torch.allclose(out.global_logits[fin_g], glob[fin_g], atol=1e-6)
    assert torch.allclose(out.local_logits[fin_l], loc[fin_l], atol=1e-6)


def test_far_ghost_gets_the_backtracking_term() -> None:
    nav = navigator()
    st = EpisodeState("x", encode_instruction("go"), TopoMap("a"), observe("a"))
    _step(nav, st, observe("a"))
    st.t = 1
    _step(nav, st, observe("b", step=1))
    st.t = 2
    res = _step(nav, st, observe("c", step=2))  # c's only candidate b is visited
    vpids = res.gmap_vpids[0]
    j = vpids.index("d")  # a ghost no local token reaches
    assert int(res.inputs.gmap_local_index[0, j]) == -1
    out = res.outs
    back = out.local_logits[0, 1]  # the candidate b, already visited
    assert bool(res.inputs.vp_cand_visited[0, 1])
    assert float(out.fused_logits[0, j]) == pytest.approx(
        float(out.global_logits[0, j] + back), abs=1e-5)
    assert st.tmap.path("c", "d") == ["b", "d"]


def test_not_found_is_the_last_class_and_wins_as_argmax() -> None:
    nav = navigator()
    st = EpisodeState("x", encode_instruction("go"), TopoMap("a"), observe("a"))
    res = _step(nav, st, observe("a"))
    nf = res.nf_index
    assert nf == res.outs.fused_logits.size(1) - 1 == len(res.gmap_vpids[0])
    assert read_decision(res, 0, nf).kind == "not_found"
    assert read_decision(res, 0, 0).kind == "stop"
    assert read_decision(res, 0, 2).kind == "move" and read_decision(res, 0, 2).target == "b"
    # a large NOT-FOUND bias makes it the argmax
    head = nav.model.not_found_head
    assert head is not None
    with torch.no_grad():
        head.net[3].bias.fill_(100.0)
    res = _step(nav, EpisodeState("x", encode_instruction("go"), TopoMap("a"), observe("a")),
                observe("a"))
    assert int(torch.argmax(res.outs.fused_logits[0])) == res.nf_index
    # without the class the decision has no extra column
    plain = Navigator(DuetModel(ModelConfig(**{**TINY.to_dict(), "not_found": False})).eval())
    r = _step(plain, EpisodeState("x", encode_instruction("go"), TopoMap("a"), observe("a")),
              observe("a"))
    assert r.nf_index == -1 and r.outs.fused_logits.size(1) == len(r.gmap_vpids[0])


def test_sprel_bias_changes_the_global_branch_only_with_graph_sprels() -> None:
    nav = navigator()
    model = nav.model
    assert model.global_encoder.sprel_linear is not None
    st = EpisodeState("x", encode_instruction("go"), TopoMap("a"), observe("a"))
    _step(nav, st, observe("a"))
    st.t = 1
    res = _step(nav, st, observe("b", step=1))
    inp = res.inputs
    with torch.no_grad():
        base = model.forward_navigation(inp).global_logits
        model.global_encoder.sprel_linear.weight.fill_(-5.0)
        biased = model.forward_navigation(inp)
    assert not torch.allclose(base, biased.global_logits, equal_nan=True)


# ---- the parameter tree: VLN-DUET's names and shapes ----------------------------------------


def duet_reference_keys(c: ModelConfig) -> dict[str, tuple[int, ...]]:
    """VLN-DUET's GlocalTextPathNavCMT state dict for REVERIE (map_nav_src, use_lang2visn_attn
    False, objects sharing img_linear when obj_feat_size == image_feat_size), enumerated by hand
    from its vilmodel.py / transformer.py -- independent of our module code."""
    H, FF, A = c.hidden_size, c.intermediate_size, c.angle_feat_size
    out: dict[str, tuple[int, ...]] = {}

    def lin(name: str, o: int, i: int) -> None:
        out[f"{name}.weight"], out[f"{name}.bias"] = (o, i), (o,)

    def ln(name: str) -> None:
        out[f"{name}.weight"], out[f"{name}.bias"] = (H,), (H,)

    def attn(p: str, qkv: str) -> None:
        for n in ("query", "key", "value"):
            lin(f"{p}.{qkv}.{n}", H, H)

    def bert_layer(p: str) -> None:
        attn(f"{p}.attention", "self")
        lin(f"{p}.attention.output.dense", H, H)
        ln(f"{p}.attention.output.LayerNorm")
        lin(f"{p}.intermediate.dense", FF, H)
        lin(f"{p}.output.dense", H, FF)
        ln(f"{p}.output.LayerNorm")

    def x_layer(p: str) -> None:
        attn(f"{p}.visn_self_att", "self")
        lin(f"{p}.visn_self_att.output.dense", H, H)
        ln(f"{p}.visn_self_att.output.LayerNorm")
        lin(f"{p}.visn_inter.dense", FF, H)
        lin(f"{p}.visn_output.dense", H, FF)
        ln(f"{p}.visn_output.LayerNorm")
        attn(f"{p}.visual_attention", "att")
        lin(f"{p}.visual_attention.output.dense", H, H)
        ln(f"{p}.visual_attention.output.LayerNorm")

    def head(p: str, d_in: int) -> None:
        lin(f"{p}.net.0", H, d_in)
        ln(f"{p}.net.2")
        lin(f"{p}.net.3", 1, H)

    out["embeddings.word_embeddings.weight"] = (c.vocab_size, H)
    out["embeddings.position_embeddings.weight"] = (c.max_position_embeddings, H)
    out["embeddings.token_type_embeddings.weight"] = (c.type_vocab_size, H)
    ln("embeddings.LayerNorm")
    for k in range(c.num_l_layers):
        bert_layer(f"lang_encoder.layer.{k}")
    lin("img_embeddings.img_linear", H, c.image_feat_size)
    ln("img_embeddings.img_layer_norm")
    lin("img_embeddings.loc_linear", H, A + 3)
    ln("img_embeddings.loc_layer_norm")
    out["img_embeddings.nav_type_embedding.weight"] = (3, H)
    ln("img_embeddings.layer_norm")
    for k in range(c.num_pano_layers):
        p = f"img_embeddings.pano_encoder.layers.{k}"
        out[f"{p}.self_attn.in_proj_weight"], out[f"{p}.self_attn.in_proj_bias"] = (3 * H, H), (3 * H,)
        lin(f"{p}.self_attn.out_proj", H, H)
        lin(f"{p}.linear1", FF, H)
        lin(f"{p}.linear2", H, FF)
        ln(f"{p}.norm1")
        ln(f"{p}.norm2")
    ln("img_embeddings.pano_encoder.norm")
    lin("local_encoder.vp_pos_embeddings.0", H, 2 * A + 6)
    ln("local_encoder.vp_pos_embeddings.1")
    lin("global_encoder.gmap_pos_embeddings.0", H, A + 3)
    ln("global_encoder.gmap_pos_embeddings.1")
    out["global_encoder.gmap_step_embeddings.weight"] = (c.max_action_steps, H)
    for branch in ("local_encoder", "global_encoder"):
        for k in range(c.num_x_layers):
            x_layer(f"{branch}.encoder.x_layers.{k}")
    lin("global_encoder.sprel_linear", 1, 1)
    head("global_sap_head", H)
    head("local_sap_head", H)
    head("sap_fuse_linear", 2 * H)
    head("og_head", H)
    return out


_META: dict[str, DuetModel] = {}


def meta_model(name: str) -> DuetModel:
    """The model on the meta device: shapes without memory (reverie-base is 182M)."""
    if name not in _META:
        with torch.device("meta"):
            _META[name] = DuetModel(MODEL_CONFIGS[name])
    return _META[name]


@pytest.mark.parametrize("name", sorted(MODEL_CONFIGS))
def test_state_dict_is_vln_duets_plus_the_not_found_head(name: str) -> None:
    ours = {k: tuple(v.shape) for k, v in meta_model(name).state_dict().items()}
    theirs = duet_reference_keys(MODEL_CONFIGS[name])
    extra = sorted(set(ours) - set(theirs))
    assert extra == [f"not_found_head.net.{n}.{p}" for n in (0, 2, 3) for p in ("bias", "weight")]
    assert not set(theirs) - set(ours)
    bad = {k: (theirs[k], ours[k]) for k in theirs if ours[k] != theirs[k]}
    assert not bad


def test_reverie_base_sizes_and_parameter_count() -> None:
    c = model_config("reverie-base")
    assert (c.hidden_size, c.num_l_layers, c.num_pano_layers, c.num_x_layers) == (768, 9, 2, 4)
    assert (c.image_feat_size, c.obj_feat_size, c.angle_feat_size) == (768, 768, 4)
    assert c.graph_sprels and c.glocal_fuse and c.not_found
    m = meta_model("reverie-base")
    # VLN-DUET's 181.1M (its key manifest's sizes) plus the NOT-FOUND head (1.18M)
    nf = parameter_count(m.not_found_head) if m.not_found_head is not None else 0
    duet = sum(math.prod(s) for s in duet_reference_keys(c).values())
    assert parameter_count(m) - nf == duet == 181_082_118
    assert nf == 2 * 768 * 768 + 768 + 2 * 768 + 768 + 1
    assert model_config("small", feature_dim=32).obj_feat_size == 32


def test_map_paths_run_through_visited_nodes_only_as_in_vln_duet() -> None:
    """A hand-built map, worked out by VLN-DUET's FloydGraph rules. a (0,0,0) sees u (2,.5,0)
    and w (2,-3,0); the agent walks a -> w -> b (4,0,0), and b sees u too. Known edges: a-u,
    a-w, w-b, b-u. Over every known edge a-b would be 2|au| = 2 sqrt(4.25) = 4.1231 through
    the ghost u; through visited nodes only it is 2|aw| = 2 sqrt(13) = 7.2111 via w. The
    ghosts' lengths: u-w via a = sqrt(4.25) + sqrt(13) = 5.6671."""
    from harness.runtime.env import Candidate, Observation

    pos = {"a": (0.0, 0.0, 0.0), "u": (2.0, 0.5, 0.0), "w": (2.0, -3.0, 0.0),
           "b": (4.0, 0.0, 0.0)}
    seen = {"a": ("u", "w"), "w": ("a", "b"), "b": ("u", "w")}

    def at(vp: str, step: int) -> Observation:
        cands = tuple(Candidate(c, 0.0, 0.0, math.dist(pos[vp], pos[c])) for c in seen[vp])
        return Observation("h", "go", "s", vp, 0.0, step, 10 - step, cands)

    tm = TopoMap("a")
    for k, vp in enumerate(("a", "w", "b")):
        tm.update(at(vp, k), pos)
    au, aw = math.sqrt(4.25), math.sqrt(13.0)
    assert tm.distance("a", "b") == pytest.approx(2 * aw, abs=1e-12)
    assert tm.path("a", "b") == ["w", "b"]
    assert tm.path("b", "a") == ["w", "a"]
    assert tm.distance("u", "w") == pytest.approx(au + aw, abs=1e-12)
    assert tm.path("u", "w") == ["a", "w"]  # the first path found (via a, before b)
    assert tm.distance("a", "u") == pytest.approx(au, abs=1e-12)  # the direct edge stays
    # DUET's position features: [.., line / 30, path length / 30, moves / 10]
    fts = tm.pos_fts("a", [None, "a", "w", "b", "u"], 0.0, 0.0, 4)
    assert fts[3, 4:].tolist() == pytest.approx([4 / 30, 2 * aw / 30, 2 / 10], abs=1e-6)
    assert fts[4, 4:].tolist() == pytest.approx([au / 30, au / 30, 1 / 10], abs=1e-6)
