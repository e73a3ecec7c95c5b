"""DUET's navigation loop, shared by the agent (one episode) and training (a batch).

``TopoMap`` is the online topological map DUET builds (``models/graph_utils.py``'s
``GraphMap``): the visited viewpoints and every candidate seen from them (ghost nodes), the
edges walked or seen with their lengths, shortest paths through the visited nodes (DUET's
``FloydGraph``), each node's
embedding (a visited node's mean panorama embedding, a ghost node's mean candidate embedding),
the step at which a node was last stood on, and the stop / grounding / NOT-FOUND scores of each
visited node. ``Navigator.step`` runs one decision for several episodes at once: the panorama
pass, the map update, the navigation pass; ``Decision`` reads its answer.

The action space of one decision is DUET's global one plus NOT-FOUND: index 0 is STOP (FOUND,
grounded by the object head), 1.. the map's nodes ([stop] + visited + ghost nodes, visited ones
masked), and the last index NOT-FOUND. Choosing a ghost node far away means walking the
shortest known path to it, one move per step.

Every angle feature (view and object tokens, map nodes, the start and the candidates) is
relative to the state's ``pose``: after a move, VLN-DUET's (``features.view_pose``: the
centre of the view the new viewpoint was seen in from the one before it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch
from torch import Tensor

from agents.duet.features import Pose, VpTokens, angle_features, vp_tokens
from agents.duet.model import DuetModel, NavInputs, NavOutputs, PanoInputs, pad_stack, seq_mask
from agents.perception_memo import PerceptionMemo
from harness.runtime.env import Observation
from harness.world.geometry import relative_heading_elevation

MAX_DIST = 30.0  # metres, DUET's normaliser of distances in position features
MAX_STEP = 10.0  # moves, of path lengths


@dataclass
class NodeScore:
    """What one decision at a visited node said: stop (FOUND) and NOT-FOUND probabilities and
    the object the grounding head picked there (None when the node had no object token)."""

    stop: float
    not_found: float
    obj_id: str | None


#: The length of a path that does not exist (VLN-DUET's ``FloydGraph`` default, kept so that
#: such a pair reads as DUET reads it; every node of a map is reachable through visited nodes)
NO_PATH = 95959595.0


class TopoMap:
    """The agent's online map of one episode (see the module docstring).

    Shortest paths are VLN-DUET's ``FloydGraph``'s: an edge is added from the viewpoint stood
    on to each of its candidates (its length kept only when shorter), and then every pair of
    known nodes is relaxed through that viewpoint alone (one step of Floyd-Warshall). So paths
    pass through visited viewpoints only: a path never runs through a ghost node, though two
    ghosts may be joined by a known edge of neither. Ties keep the first path found."""

    def __init__(self, start: str, position: dict[str, tuple[float, float, float]] | None = None
                 ) -> None:
        self.start = start
        self.positions: dict[str, tuple[float, float, float]] = dict(position or {})
        self.nodes: list[str] = []  # insertion order: DUET's dict order
        self.visited: set[str] = set()
        self._dis: dict[str, dict[str, float]] = {}
        #: (a, b) -> the visited node a shortest a-b path was last relaxed through ("" : the
        #: direct edge)
        self._via: dict[str, dict[str, str]] = {}
        self.embeds: dict[str, tuple[Tensor, int]] = {}
        self.step_ids: dict[str, int] = {}
        self.scores: dict[str, NodeScore] = {}

    def _add(self, vp: str) -> None:
        if vp not in self._dis:
            self._dis[vp] = {}
            self._via[vp] = {}
            self.nodes.append(vp)

    def _add_edge(self, a: str, b: str, length: float) -> None:
        if length < self._dis[a].get(b, NO_PATH):
            self._dis[a][b] = self._dis[b][a] = length
            self._via[a][b] = self._via[b][a] = ""

    def _relax(self, k: str) -> None:
        dk = self._dis[k]
        for x in self._dis:
            dx = self._dis[x]
            xk = dx.get(k, NO_PATH)
            if x == k or xk >= NO_PATH:
                continue
            for y, ky in dk.items():
                if y == x or y == k:
                    continue
                if xk + ky < dx.get(y, NO_PATH):
                    dx[y] = self._dis[y][x] = xk + ky
                    self._via[x][y] = self._via[y][x] = k

    def update(self, obs: Observation, positions: dict[str, tuple[float, float, float]]) -> None:
        """Stand on ``obs.viewpoint``: mark it visited, add its candidates and edges, and
        relax every known path through it."""
        here = obs.viewpoint
        self.positions.update(positions)
        self._add(here)
        for c in obs.candidates:
            self._add(c.viewpoint)
            self._add_edge(here, c.viewpoint, float(c.distance))
        self._relax(here)
        self.visited.add(here)

    def edges(self) -> list[tuple[str, str, float]]:
        """The known edges and path lengths, each pair once (a, b in map order)."""
        order = {v: i for i, v in enumerate(self.nodes)}
        return [(a, b, d) for a in self.nodes for b, d in self._dis[a].items()
                if order[a] < order[b]]

    def lengths_from(self, src: str) -> dict[str, float]:
        """The known-path length from ``src`` to every node (``NO_PATH`` where none)."""
        row = self._dis[src]
        return {v: 0.0 if v == src else row.get(v, NO_PATH) for v in self.nodes}

    def distance(self, a: str, b: str) -> float:
        return 0.0 if a == b else self._dis[a].get(b, NO_PATH)

    def path(self, a: str, b: str) -> list[str]:
        """The viewpoints after ``a`` up to ``b`` along the shortest known path (through
        visited viewpoints only)."""
        if a == b:
            return []
        k = self._via[a].get(b)
        if k is None:
            raise KeyError(f"no known path from {a} to {b}")
        return [b] if k == "" else self.path(a, k) + self.path(k, b)

    def update_embed(self, vp: str, embed: Tensor, rewrite: bool = False) -> None:
        if rewrite or vp not in self.embeds:
            self.embeds[vp] = (embed, 1)
        else:
            s, n = self.embeds[vp]
            self.embeds[vp] = (s + embed, n + 1)

    def embed(self, vp: str) -> Tensor:
        s, n = self.embeds[vp]
        return s / n

    def gmap_vpids(self) -> list[str | None]:
        """[stop] + visited + ghost nodes (DUET's ``enc_full_graph``)."""
        vis = [v for v in self.nodes if v in self.visited]
        ghost = [v for v in self.nodes if v not in self.visited]
        return [None, *vis, *ghost]

    def ghosts(self) -> list[str]:
        return [v for v in self.nodes if v not in self.visited]

    def pos_fts(self, cur: str, vpids: list[str | None], heading: float, elevation: float,
                angle_feat_size: int) -> np.ndarray:
        """(len, angle+3): direction of each node from ``cur`` relative to the agent's pose
        (``heading``, ``elevation``: absolute, radians), then
        straight-line distance / 30, known-path distance / 30, known-path moves / 10 (known
        paths run through visited nodes only)."""
        hs, es, dists = [], [], []
        for vp in vpids:
            if vp is None:
                hs.append(0.0)
                es.append(0.0)
                dists.append((0.0, 0.0, 0.0))
                continue
            h, e, d = relative_heading_elevation(self.positions[cur], self.positions[vp],
                                                 heading, elevation)
            if vp == cur:
                h, e, d = -heading, -elevation, 0.0  # DUET's arcsin(0 / 1e-8) = 0 heading
            dists.append((d / MAX_DIST, self.distance(cur, vp) / MAX_DIST,
                          len(self.path(cur, vp)) / MAX_STEP))
            hs.append(h)
            es.append(e)
        ang = angle_features(np.array(hs), np.array(es), angle_feat_size)
        return np.concatenate([ang, np.array(dists, np.float32).reshape(-1, 3)], 1)


@dataclass
class EpisodeState:
    """One episode as the navigator sees it: its map, current observation, decision count, and
    the pose it faces (None: the observation's heading at elevation 0, as with ``exact_start``
    at the start and with ``exact_pose`` after a move)."""

    instr_id: str
    txt_ids: list[int]
    tmap: TopoMap
    obs: Observation
    t: int = 0
    path: list[str] = field(default_factory=list)
    pose: Pose | None = None

    def facing(self) -> Pose:
        return self.pose or Pose(self.obs.heading)


@dataclass
class StepResult:
    """One decision for N episodes: the model's outputs, the inputs they came from, and for
    each episode its map node ids (index -> viewpoint, None for [stop]), its tokens, and where
    NOT-FOUND sits in the logits (-1 without the class)."""

    outs: NavOutputs
    inputs: NavInputs
    gmap_vpids: list[list[str | None]]
    tokens: list[VpTokens]
    nf_index: int

    def probs(self) -> Tensor:
        return torch.softmax(self.outs.fused_logits, 1)


@dataclass(frozen=True)
class _Pano:
    """A memoised panorama pass: the tokens, the pass's inputs and outputs."""

    tokens: list[VpTokens]
    inputs: PanoInputs
    embeds: Tensor
    masks: Tensor

    def nbytes(self) -> int:
        return (self.embeds.nbytes + self.masks.nbytes
                + sum(t.view_fts.nbytes + t.view_loc.nbytes + t.obj_fts.nbytes
                      + t.obj_loc.nbytes for t in self.tokens)
                + sum(x.nbytes for x in (self.inputs.view_fts, self.inputs.loc_fts,
                                         self.inputs.nav_types) if x is not None))


class Navigator:
    """Runs DUET's decisions with one model (see the module docstring)."""

    def __init__(self, model: DuetModel, max_objects: int = 20, backend: str | None = None,
                 pano_memo_bytes: int = 0) -> None:
        self.model = model
        self.max_objects = max_objects
        self.backend = backend
        # One episode's decision at a time (the agent): the tokens and panorama pass of each
        # (perception object, heading, candidates) seen, up to this many bytes of embeddings;
        # episodes that stand where others stood facing the same way repeat both. A replay's
        # batch takes each episode's pass from it too; training's batches (a navigator without
        # the memo) pad their panoramas into one pass.
        self._pano_memo: PerceptionMemo[_Pano] | None = (
            PerceptionMemo(pano_memo_bytes, size=_Pano.nbytes) if pano_memo_bytes > 0 else None)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def encode_text(self, states: list[EpisodeState]) -> tuple[Tensor, Tensor]:
        lens = torch.tensor([len(s.txt_ids) for s in states])
        ids = torch.zeros((len(states), int(lens.max())), dtype=torch.long)
        for i, s in enumerate(states):
            ids[i, :len(s.txt_ids)] = torch.tensor(s.txt_ids)
        mask = seq_mask(lens)
        ids, mask = ids.to(self.device), mask.to(self.device)
        return self.model.forward_text(ids, mask), mask

    def tokens(self, obs: Observation, pose: Pose | None = None) -> VpTokens:
        c = self.model.config
        return vp_tokens(obs, image_feat_size=c.image_feat_size, obj_feat_size=c.obj_feat_size,
                         angle_feat_size=c.angle_feat_size, max_objects=self.max_objects,
                         backend=self.backend, pose=pose)

    def _pano_inputs(self, toks: list[VpTokens]) -> PanoInputs:
        c = self.model.config
        dev = self.device
        length = max(t.n_views + t.n_objs for t in toks)
        view = pad_stack([torch.from_numpy(t.view_fts) for t in toks])
        has_obj = c.obj_feat_size > 0 and any(t.n_objs for t in toks)
        obj = None
        if has_obj:
            n_obj = max(max(t.n_objs for t in toks), 1)
            obj = pad_stack([torch.from_numpy(t.obj_fts) for t in toks], n_obj).to(dev)
        loc = pad_stack([torch.from_numpy(np.concatenate([t.view_loc, t.obj_loc], 0))
                         for t in toks], length)
        nav = torch.zeros((len(toks), length), dtype=torch.long)
        for i, t in enumerate(toks):
            nav[i, :len(t.cand_vpids)] = 1
            nav[i, t.n_views:t.n_views + t.n_objs] = 2
        return PanoInputs(view_fts=view.to(dev), obj_fts=obj, loc_fts=loc.to(dev),
                          nav_types=nav.to(dev),
                          view_lens=torch.tensor([t.n_views for t in toks], device=dev),
                          obj_lens=torch.tensor([t.n_objs if has_obj else 0 for t in toks],
                                                device=dev))

    def _panorama(self, states: list[EpisodeState]
                  ) -> tuple[list[VpTokens], PanoInputs, Tensor, Tensor]:
        """The tokens of each state's observation and the panorama pass over them (from the
        memo for a single episode that stood here facing this way before)."""
        def run() -> _Pano:
            toks = [self.tokens(s.obs, s.facing()) for s in states]
            pano = self._pano_inputs(toks)
            embeds, masks = self.model.forward_panorama(pano)
            return _Pano(toks, pano, embeds, masks)

        if self._pano_memo is None:
            done = run()
        elif len(states) == 1:
            # the tokens read its perception, heading, candidates and the pose
            obs, pose = states[0].obs, states[0].facing()
            done = self._pano_memo.get(obs.perception, (obs.viewpoint, obs.heading, pose,
                                                        obs.candidates), run)
        else:
            # a replay's batch (the agent's ``prepare``): each episode's pass as it is alone
            # (from the memo, or made alone and kept there), so only the navigation pass is
            # shared; the passes are cheap next to the tokens they read
            return self._stack_panoramas([self._panorama([s]) for s in states])
        return done.tokens, done.inputs, done.embeds, done.masks

    def _stack_panoramas(self, done: list[tuple[list[VpTokens], PanoInputs, Tensor, Tensor]]
                         ) -> tuple[list[VpTokens], PanoInputs, Tensor, Tensor]:
        """Single-episode panorama passes as one padded batch (padding masked out)."""
        toks = [d[0][0] for d in done]
        length = max(d[2].size(1) for d in done)
        embeds = pad_stack([d[2][0] for d in done], length)
        masks = pad_stack([d[3][0] for d in done], length)
        return toks, self._pano_inputs(toks), embeds, masks

    def step(self, states: list[EpisodeState], txt_embeds: Tensor, txt_masks: Tensor,
             positions: list[dict[str, tuple[float, float, float]]]) -> StepResult:
        """One decision of every episode in ``states`` (their text rows in ``txt_*``):
        updates each map with the current observation, then scores the actions."""
        dev = self.device
        for s, pos in zip(states, positions, strict=True):
            s.tmap.update(s.obs, pos)
            s.tmap.step_ids[s.obs.viewpoint] = s.t + 1
        toks, pano, pano_embeds, pano_masks = self._panorama(states)
        m = pano_masks.unsqueeze(2).float()
        avg = (pano_embeds * m).sum(1) / m.sum(1)
        for i, (s, t) in enumerate(zip(states, toks, strict=True)):
            s.tmap.update_embed(s.obs.viewpoint, avg[i], rewrite=True)
            for j, vp in enumerate(t.cand_vpids):
                if vp not in s.tmap.visited:
                    s.tmap.update_embed(vp, pano_embeds[i, j])

        # global map inputs
        c = self.model.config
        all_vpids = [s.tmap.gmap_vpids() for s in states]
        g_len = max(len(v) for v in all_vpids)
        n = len(states)
        g_embeds, g_steps, g_pos, g_visited = [], [], [], []
        g_dists = torch.zeros((n, g_len, g_len))
        for i, (s, vpids) in enumerate(zip(states, all_vpids, strict=True)):
            tm = s.tmap
            nodes = [tm.embed(v) for v in vpids[1:] if v is not None]
            g_embeds.append(torch.stack([torch.zeros_like(nodes[0]), *nodes], 0))
            g_steps.append(torch.tensor([tm.step_ids.get(v, 0) if v else 0 for v in vpids]))
            pose = s.facing()
            g_pos.append(torch.from_numpy(tm.pos_fts(s.obs.viewpoint, vpids, pose.heading,
                                                     pose.elevation, c.angle_feat_size)))
            g_visited.append(torch.tensor([v is not None and v in tm.visited for v in vpids]))
            named = cast(list[str], vpids[1:])  # every node after [stop] has an id
            for a in range(1, len(vpids) - 1):
                # the known-path lengths from node a to the later nodes (their row and column)
                lengths = tm.lengths_from(named[a - 1])
                row = torch.tensor([float(lengths[vb]) for vb in named[a:]])
                g_dists[i, a, a + 1:len(vpids)] = row
                g_dists[i, a + 1:len(vpids), a] = row
        g_lens = torch.tensor([len(v) for v in all_vpids])

        # local inputs: [stop] + the panorama tokens
        vp_img = torch.cat([torch.zeros_like(pano_embeds[:, :1]), pano_embeds], 1)
        n_vp = vp_img.size(1)
        vp_pos = torch.zeros((n, n_vp, 2 * c.angle_feat_size + 6))
        local_index = torch.full((n, g_len), -2, dtype=torch.long)
        cand_visited = torch.zeros((n, n_vp), dtype=torch.bool)
        for i, (s, t) in enumerate(zip(states, toks, strict=True)):
            tm, here = s.tmap, s.obs.viewpoint
            k = c.angle_feat_size + 3
            pose = s.facing()
            start = tm.pos_fts(here, [tm.start], pose.heading, pose.elevation,
                               c.angle_feat_size)
            vp_pos[i, :, :k] = torch.from_numpy(start)
            if t.cand_vpids:
                cand = tm.pos_fts(here, list(t.cand_vpids), pose.heading, pose.elevation,
                                  c.angle_feat_size)
                vp_pos[i, 1:len(t.cand_vpids) + 1, k:] = torch.from_numpy(cand)
            where = {vp: j + 1 for j, vp in enumerate(t.cand_vpids)}
            for j, vp in enumerate(t.cand_vpids):
                cand_visited[i, j + 1] = vp in tm.visited
            for j, node in enumerate(all_vpids[i]):
                if j == 0 or node is None or node in tm.visited:
                    continue
                local_index[i, j] = where.get(node, -1)
        nav_types = pano.nav_types
        ones = torch.ones((n, 1), dtype=torch.bool, device=dev)
        inputs = NavInputs(
            txt_embeds=txt_embeds, txt_masks=txt_masks,
            gmap_img_embeds=pad_stack(g_embeds, g_len),
            gmap_step_ids=pad_stack(g_steps, g_len).clamp(max=c.max_action_steps - 1).to(dev),
            gmap_pos_fts=pad_stack(g_pos, g_len).to(dev),
            gmap_masks=seq_mask(g_lens, g_len).to(dev),
            gmap_pair_dists=g_dists.to(dev),
            gmap_visited_masks=pad_stack(g_visited, g_len).to(dev),
            vp_img_embeds=vp_img, vp_pos_fts=vp_pos.to(dev),
            vp_masks=seq_mask(pano.view_lens + pano.obj_lens + 1, n_vp),
            vp_nav_masks=torch.cat([ones, nav_types == 1], 1),
            vp_obj_masks=torch.cat([~ones, nav_types == 2], 1),
            gmap_local_index=local_index.to(dev), vp_cand_visited=cand_visited.to(dev))
        outs = self.model.forward_navigation(inputs)
        nf = g_len if self.model.not_found_head is not None else -1
        return StepResult(outs=outs, inputs=inputs, gmap_vpids=all_vpids, tokens=toks,
                          nf_index=nf)


@dataclass(frozen=True)
class Decision:
    """What one episode's decision says.

    kind: ``move`` (to ``target``, a ghost node), ``stop`` (FOUND) or ``not_found``.
    index: the chosen class. probs: the softmax of the fused logits (STOP, nodes, NOT-FOUND).
    obj_id: the object the grounding head picks at the current viewpoint (None: no object).
    """

    kind: str
    index: int
    target: str | None
    stop_prob: float
    not_found_prob: float
    obj_id: str | None


def read_decision(result: StepResult, i: int, index: int) -> Decision:
    """Episode ``i``'s decision when class ``index`` is chosen."""
    probs = result.probs()[i]
    vpids = result.gmap_vpids[i]
    toks = result.tokens[i]
    obj_id = None
    if toks.n_objs:
        ol = result.outs.obj_logits[i, 1 + toks.n_views:1 + toks.n_views + toks.n_objs]
        obj_id = toks.obj_ids[int(torch.argmax(ol))]
    nf_p = float(probs[result.nf_index]) if result.nf_index >= 0 else 0.0
    target: str | None
    if result.nf_index >= 0 and index == result.nf_index:
        kind, target = "not_found", None
    elif index == 0:
        kind, target = "stop", None
    else:
        kind, target = "move", vpids[index]
    return Decision(kind=kind, index=index, target=target, stop_prob=float(probs[0]),
                    not_found_prob=nf_p, obj_id=obj_id)


def argmax_index(result: StepResult, i: int) -> int:
    logits = result.outs.fused_logits[i]
    best = int(torch.argmax(logits))
    if math.isinf(float(logits[best])):
        return 0
    return best
