"""The DUET (+NOT-FOUND) agent: replays a trained checkpoint on the harness's graph env.

Per episode it encodes the instruction once, then at each decision runs the panorama and
navigation passes on the current viewpoint (all its view and object tokens in one batch) and
updates its topological map from the observation (``agents.duet.policy``). The decision is
DUET's global one plus NOT-FOUND:

* a map node: walk the shortest path over known edges to it, one move per step (the moves in
  between are steps of the same decision, logged as such);
* STOP: FOUND, grounded by the object head (the ``obj_id`` of the chosen object token); with
  ``return_to_best`` the agent first walks back to the visited node whose stop probability was
  highest, as DUET's rollout does, when the step budget allows;
* NOT-FOUND: when that class is the argmax.

An episode starts facing VLN-DUET's start pose (the start heading on its nearest 30-degree
step, as MatterSim's discretised views put it; ``exact_start`` keeps the exact heading).
After a move the agent faces VLN-DUET's pose (the centre of the view the new viewpoint was
seen in: heading rounded to 30 degrees, elevation -30, 0 or +30), and every angle and position
feature of the next decision is relative to it; ``exact_pose`` keeps the exact direction of
the move at elevation 0 instead.

DUET ends after ``max_action_len`` decisions or when no ghost node is left; there, without a
STOP or NOT-FOUND argmax, it decides by the larger of the two probabilities. Moves that do not
fit the env's step budget end the episode the same way. The agent sees only the seam's context
(episode spec, observations, navigation-graph positions); the checkpoint is found under the
cache root unless ``--set checkpoint=PATH`` names one.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from agents.duet.checkpoint import (
    CheckpointError,
    LoadedCheckpoint,
    find_selected,
    load_checkpoint,
)
from agents.duet.config import DuetConfig
from agents.duet.digest import weights_digest
from agents.duet.features import encode_instruction, start_pose, view_pose
from agents.duet.model import DuetModel, pad_stack
from agents.duet.policy import (
    Decision,
    EpisodeState,
    Navigator,
    NodeScore,
    StepResult,
    TopoMap,
    argmax_index,
    read_decision,
)
from harness.core.errors import HarnessError
from harness.core.paths import checkpoints_dir
from harness.runtime.agent_api import AgentContext, EpisodeSpec, NavGraphView, agent
from harness.runtime.env import Action, Observation

#: The agent's memo of panorama passes (``Navigator``), in bytes of tensors and tokens.
PANO_MEMO_BYTES = 64 << 20


@dataclass
class _Episode:
    state: EpisodeState
    graph: NavGraphView
    txt: torch.Tensor
    txt_mask: torch.Tensor
    pending: list[str] = field(default_factory=list)
    final: Action | None = None  # the decision to give once ``pending`` is walked


class DuetAgent:
    """See the module docstring. ``model`` may be given directly (training's validation)."""

    def __init__(self, context: AgentContext, model: DuetModel | None = None,
                 checkpoint: LoadedCheckpoint | None = None) -> None:
        cfg: DuetConfig = context.config
        self.context = context
        self.cfg = cfg
        torch.set_num_threads(max(1, cfg.threads))
        self.checkpoint = checkpoint
        if model is None:
            if checkpoint is None:
                path = checkpoint_path(cfg, context.checkpoints)
                checkpoint = load_checkpoint(path)
                self.checkpoint = checkpoint
            model = checkpoint.model
        self.model = model
        mc = model.config
        if cfg.feature_dim and cfg.feature_dim != mc.image_feat_size:
            raise HarnessError(f"duet: feature_dim={cfg.feature_dim} but the checkpoint's model "
                               f"reads {mc.image_feat_size}-d view features")
        self.nav = Navigator(model, max_objects=cfg.max_objects, backend=cfg.features or None,
                             pano_memo_bytes=PANO_MEMO_BYTES)
        #: episodes played in lockstep (``prepare``): the replay resets this many at a time
        if cfg.batch_size < 1:
            raise HarnessError(f"duet: batch_size={cfg.batch_size}: it must be at least 1")
        self.batch_size = cfg.batch_size
        #: handle -> its episode, the latest ``batch_size`` reset (a batch's, or the one)
        self._eps: OrderedDict[str, _Episode] = OrderedDict()
        #: handle -> the batched pass of its current decision and its row there (``prepare``)
        self._prepared: dict[str, tuple[StepResult, int]] = {}

    def describe(self) -> str:
        if self.checkpoint is None:
            return "duet model in memory"
        prov = self.checkpoint.provenance
        what = prov.get("train_config", {}).get("model") or prov.get("model", "?")
        # No absolute path: the same checkpoint elsewhere must give the same run bytes.
        name = f"{self.checkpoint.path.parent.name}/{self.checkpoint.path.name}"
        return (f"duet checkpoint {name} sha256 {self.checkpoint.sha256[:12]} "
                f"(model {what}, epoch {prov.get('epoch', prov.get('duet_epoch', '?'))})")

    def reset(self, spec: EpisodeSpec) -> None:
        if any(m.training for m in self.model.modules()):  # eval() walks every module
            self.model.eval()
        graph = self.context.graph(spec.scan)
        state = EpisodeState(instr_id=spec.handle,
                             txt_ids=encode_instruction(spec.instruction),
                             tmap=TopoMap(spec.start), obs=None)  # type: ignore[arg-type]
        with torch.no_grad():
            txt, mask = self.nav.encode_text([state])
        self._eps.pop(spec.handle, None)
        self._eps[spec.handle] = _Episode(state=state, graph=graph, txt=txt, txt_mask=mask)
        while len(self._eps) > self.batch_size:
            old, _ = self._eps.popitem(last=False)
            self._prepared.pop(old, None)
        self._prepared.pop(spec.handle, None)
        self.context.log.event("ok", self.describe())

    def episode(self, handle: str) -> _Episode:
        """The state of the episode of ``handle`` (one of the latest ``batch_size`` reset)."""
        ep = self._eps.get(handle)
        if ep is None:
            raise HarnessError("duet: act() before reset()")
        return ep

    def _episode(self, obs: Observation) -> _Episode:
        return self.episode(obs.handle)

    def _begin(self, ep: _Episode, obs: Observation) -> EpisodeState:
        """The state of a decision on ``obs`` (the first decision faces the start pose)."""
        st = ep.state
        st.obs = obs
        if st.t == 0 and not self.cfg.exact_start:
            st.pose = start_pose(obs.heading)
        return st

    def prepare(self, observations: Sequence[Observation]) -> None:
        """A lockstep round (``batch_size`` > 1): one navigation pass over every episode
        that decides now (not walking a known path), its row kept for its ``act``. A round
        with one such episode leaves it to ``act``, as an episode played alone."""
        deciding = [(obs, ep) for obs in observations
                    if not (ep := self._episode(obs)).pending and ep.final is None]
        if len(deciding) < 2:
            return
        states = [self._begin(ep, obs) for obs, ep in deciding]
        txt, mask = _stack_text([ep for _, ep in deciding])
        with torch.no_grad():
            res = self.nav.step(states, txt, mask,
                                [self._positions(obs, ep.graph) for obs, ep in deciding])
        for i, (obs, _) in enumerate(deciding):
            self._prepared[obs.handle] = (res, i)

    def _positions(self, obs: Observation, graph: NavGraphView) -> dict[str, Any]:
        vps = [obs.viewpoint, *(c.viewpoint for c in obs.candidates)]
        return {v: graph.position(v) for v in vps}

    def act(self, obs: Observation) -> Action:
        ep = self._episode(obs)
        log = self.context.log
        if ep.pending:
            nxt = ep.pending.pop(0)
            log.observation(f"at {obs.viewpoint}: walking the known path, {len(ep.pending)} "
                            "more move(s) after this one")
            log.parsed(f'move "{nxt}" (walking)')
            log.event("ok", "walk step")
            return self._face(ep, obs, Action.move(nxt))
        if ep.final is not None:
            final, ep.final = ep.final, None
            log.observation(f"at {obs.viewpoint}: back at the best stop node")
            log.parsed(_action_text(final))
            log.event("ok", "decision after walking back")
            return final

        prepared = self._prepared.pop(obs.handle, None)
        if prepared is not None:
            st = ep.state
            res, i = prepared
        else:
            st = self._begin(ep, obs)
            with torch.no_grad():
                res = self.nav.step([st], ep.txt, ep.txt_mask, [self._positions(obs, ep.graph)])
            i = 0
        dec = read_decision(res, i, argmax_index(res, i))
        st.tmap.scores[obs.viewpoint] = NodeScore(stop=dec.stop_prob,
                                                  not_found=dec.not_found_prob,
                                                  obj_id=dec.obj_id)
        st.t += 1
        log.observation(_summary(obs, res, dec, i))
        action = self._decide(ep, dec, obs, st)
        text = _action_text(action)
        if ep.pending:
            goal = ep.pending[-1]
            text += f' (toward "{goal}", {len(ep.pending) + 1} moves)'
        log.parsed(text)
        log.event("ok", f"decision {st.t}: {dec.kind} p_stop={dec.stop_prob:.3f} "
                        f"p_nf={dec.not_found_prob:.3f}")
        return self._face(ep, obs, action)

    def _face(self, ep: _Episode, obs: Observation, action: Action) -> Action:
        """Set the pose the agent will face after ``action`` (a move: VLN-DUET's, the view
        the next viewpoint is seen in from here; unchanged with ``exact_pose``)."""
        if action.viewpoint is not None:
            ep.state.pose = None if self.cfg.exact_pose else view_pose(obs, action.viewpoint)
        return action

    def _decide(self, ep: _Episode, dec: Decision, obs: Observation, st: EpisodeState
                ) -> Action:
        forced = st.t >= self.cfg.max_action_len or not st.tmap.ghosts()
        if dec.kind == "move" and dec.target is not None and not forced:
            path = st.tmap.path(obs.viewpoint, dec.target)
            if path and len(path) <= obs.steps_left:
                ep.pending = path[1:]
                return Action.move(path[0])
        if dec.kind == "not_found" or (dec.kind == "move" and dec.not_found_prob > dec.stop_prob):
            return Action.not_found()
        return self._found(ep, obs, st)

    def _found(self, ep: _Episode, obs: Observation, st: EpisodeState) -> Action:
        here = obs.viewpoint
        # VLN-DUET's rollout: the first node, in the order the map scored them, of the highest
        # stop score (a strict ">" over node_stop_scores); max keeps the first of equal keys
        node, score = max(st.tmap.scores.items(), key=lambda kv: kv[1].stop)
        if self.cfg.return_to_best and node != here:
            path = st.tmap.path(here, node)
            if path and len(path) <= obs.steps_left:
                ep.pending = path[1:]
                ep.final = Action.found(score.obj_id)
                return Action.move(path[0])
        return Action.found(st.tmap.scores[here].obj_id)


def _action_text(a: Action) -> str:
    if a.viewpoint is not None:
        return f'move "{a.viewpoint}"'
    if a.kind.value == "found":
        return f'found "{a.obj_id}"' if a.obj_id else "found (no object)"
    return str(a.kind.value)


def _stack_text(eps: Sequence[_Episode]) -> tuple[torch.Tensor, torch.Tensor]:
    """The episodes' instruction encodings (each made alone, at ``reset``) as one padded
    batch, with its mask: padding is masked out of every attention over the text."""
    return (pad_stack([ep.txt[0] for ep in eps]), pad_stack([ep.txt_mask[0] for ep in eps]))


def _summary(obs: Observation, res: StepResult, dec: Decision, i: int = 0) -> str:
    """One line per decision: where, what the model saw, what it scored highest (``i``: the
    episode's row of ``res``)."""
    toks = res.tokens[i]
    probs = res.probs()[i]
    vpids = res.gmap_vpids[i]
    visited = res_visited(res, i)
    ranked = sorted(((float(probs[j]), vp) for j, vp in enumerate(vpids) if j > 0
                     and vp is not None and vp not in visited), reverse=True)[:3]
    tops = ", ".join(f"{vp} {p:.3f}" for p, vp in ranked)
    pairs = list(zip(toks.obj_labels, toks.obj_ids, strict=True))[:8]
    objs = ", ".join(f"{lab}#{oid}" for lab, oid in pairs)
    n_ghost = sum(1 for v in vpids[1:] if v is not None and v not in visited)
    return (f"at {obs.viewpoint} (step {obs.step}, {obs.steps_left} moves left): "
            f"{len(obs.candidates)} candidates, {toks.n_views} view tokens, {toks.n_objs} "
            f"objects [{objs}]; map {len(vpids) - 1 - n_ghost} visited + {n_ghost} ghost "
            f"nodes; p(STOP)={dec.stop_prob:.3f} p(NOT-FOUND)={dec.not_found_prob:.3f}; "
            f"best nodes: {tops or 'none'}; grounding: {dec.obj_id or 'none'}")


def res_visited(res: StepResult, i: int = 0) -> set[str]:
    vis = res.inputs.gmap_visited_masks[i]
    return {vp for j, vp in enumerate(res.gmap_vpids[i]) if vp is not None and bool(vis[j])}


def checkpoint_path(cfg: DuetConfig, checkpoints: Path | None) -> Path:
    """The checkpoint a replay loads: ``checkpoint`` when set, else the selected one that
    ``harness train duet --config <train_config>`` left in the run's checkpoints folder."""
    if cfg.checkpoint:
        return Path(cfg.checkpoint)
    return find_selected(cfg.train_config, root=(checkpoints or checkpoints_dir()) / "duet")


def checkpoint_artifacts(cfg: DuetConfig, checkpoints: Path) -> dict[str, str]:
    """The checkpoint's model hash (``weights_sha256``, memoised: ``digest``) for the run id: a
    retrained model is another run, the same model copied elsewhere is the same one."""
    path = checkpoint_path(cfg, checkpoints)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    return {"checkpoint": weights_digest(path)}


def checkpoint_files(cfg: DuetConfig, checkpoints: Path) -> list[Path]:
    """The checkpoint file the agent loads (an isolated DUET gets a copy of it alone)."""
    return [checkpoint_path(cfg, checkpoints)]


@agent("duet", config=DuetConfig, perception=True, artifacts=checkpoint_artifacts,
       artifact_files=checkpoint_files, batch=lambda cfg: cfg.batch_size)
def make_duet(context: AgentContext) -> DuetAgent:
    return DuetAgent(context)
