"""Query-centric encoder: scene cloud + end-effector state + query -> queried states.

The paper's Section IV-B: a PointNet over the scene cloud; lookup-table embeddings of the skill
``l``, the part ``i`` and the contact point ``j``; a fully connected layer on the end-effector
state; all concatenated and fused by an MLP with dropout, which regresses the queried part's
position ``P_i`` and rotation ``R_i`` and the contact point's position ``P_j``. Loss: equation 2,
``alpha |P_i^ - P_i|^2 + beta |R_i^ - R_i|^2 + gamma |P_j^ - P_j|^2`` on normalised targets (the
contact term masked for queries without a contact).
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from qdp.models import Normalizer, PointNet
from qdp.policies.qdp.config import EncoderConfig, from_dict
from qdp.policies.qdp.states import EE_DIM, rot_dim


class EncoderNet(nn.Module):
    """The network, on normalised inputs.

    Shapes: ``points (B, N, 3)``, ``ee (B, 10)``, ``query (B, 3)`` long ``[skill, part, contact]``
    (contact ``-1`` = none) -> ``(B, 3 + rot_dim + 3)`` normalised ``[P_i, R_i, P_j]``.
    """

    def __init__(self, cfg: EncoderConfig, n_skills: int, n_parts: int, n_contacts: int):
        super().__init__()
        self.n_skills, self.n_parts, self.n_contacts = n_skills, n_parts, n_contacts
        self.query = cfg.query
        self.pointnet = PointNet(3, cfg.pointnet_dims, cfg.point_feat, norm="layer", pool=cfg.pool)
        e = cfg.embed_dim
        self.skill_emb = nn.Embedding(n_skills, e)
        self.part_emb = nn.Embedding(n_parts, e)
        self.contact_emb = nn.Embedding(n_contacts + 1, e)  # last row = no contact
        self.ee = nn.Sequential(nn.Linear(EE_DIM, cfg.ee_dim), nn.ReLU())
        layers: list[nn.Module] = []
        d = cfg.point_feat + (3 * e if cfg.query else 0) + cfg.ee_dim
        for h in cfg.fusion_dims:
            layers += [nn.Linear(d, h), nn.ReLU(), nn.Dropout(cfg.dropout)]
            d = h
        self.fusion = nn.Sequential(*layers)
        r = rot_dim(cfg.rotation)
        self.head = nn.Linear(d, 3 + r + 3 if cfg.query else n_parts * (3 + r) + n_contacts * 3)

    def forward(self, points: torch.Tensor, ee: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        """Query-centric: ``(B, 3 + r + 3)``; w/o query: ``(B, P (3 + r) + C 3)`` (all parts, then all contacts)."""
        feats = [self.pointnet(points)]
        if self.query:
            contact = torch.where(query[:, 2] < 0, torch.full_like(query[:, 2], self.n_contacts), query[:, 2])
            feats += [self.skill_emb(query[:, 0]), self.part_emb(query[:, 1]), self.contact_emb(contact)]
        feats.append(self.ee(ee))
        return self.head(self.fusion(torch.cat(feats, dim=-1)))


def _mlp(d: int, dims: tuple[int, ...], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in dims:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, out))


def nearest_points(points: torch.Tensor, centre: torch.Tensor, k: int) -> torch.Tensor:
    """``points (B, N, 3)``, ``centre (B, 3)`` -> the ``k`` points nearest the centre ``(B, k, 3)``
    (repeated when ``N < k``)."""
    d = (points - centre[:, None]).square().sum(-1)
    k_eff = min(k, points.shape[1])
    idx = d.topk(k_eff, dim=1, largest=False).indices
    if k_eff < k:
        idx = idx[:, torch.arange(k, device=idx.device) % k_eff]
    return torch.gather(points, 1, idx[..., None].expand(-1, -1, 3))


class Refiner(nn.Module):
    """Second, local stage of the encoder (our addition to the paper's design).

    A max-pooled global feature of a 1024-point cloud places a part only to about the point
    spacing (several mm), while insertion has 1.5 mm of clearance. So around each coarse estimate
    — the queried part's and the contact point's — the ``refine_points`` nearest points are taken,
    expressed relative to that estimate in units of ``refine_scale``, and a small PointNet (max and
    mean pooling) with the query embeddings (and, for the part, the end-effector relative to it)
    regresses the correction of the position (and the part's rotation).
    """

    def __init__(self, cfg: EncoderConfig, n_skills: int, n_parts: int, n_contacts: int, rot: int):
        super().__init__()
        e = cfg.embed_dim
        self.cfg = cfg
        self.skill_emb = nn.Embedding(n_skills, e)
        self.part_emb = nn.Embedding(n_parts, e)
        self.contact_emb = nn.Embedding(n_contacts + 1, e)
        self.part_net = PointNet(3, cfg.refine_dims, cfg.refine_feat, norm="layer", pool="maxmean")
        self.contact_net = PointNet(3, cfg.refine_dims, cfg.refine_feat, norm="layer", pool="maxmean")
        self.part_head = _mlp(cfg.refine_feat + 3 * e + EE_DIM, (128,), 3 + rot)
        self.contact_head = _mlp(cfg.refine_feat + 3 * e, (128,), 3)
        self.n_contacts = n_contacts

    def forward(self, points, ee, query, part_c, contact_c):
        """Raw metres in; returns ``d_part (B, 3)`` m, ``rot_delta (B, rot)`` (normalised units),
        ``d_contact (B, 3)`` m."""
        s = self.cfg.refine_scale
        contact = torch.where(query[:, 2] < 0, torch.full_like(query[:, 2], self.n_contacts), query[:, 2])
        q = torch.cat([self.skill_emb(query[:, 0]), self.part_emb(query[:, 1]), self.contact_emb(contact)], -1)
        loc_p = (nearest_points(points, part_c, self.cfg.refine_points) - part_c[:, None]) / s
        loc_c = (nearest_points(points, contact_c, self.cfg.refine_points) - contact_c[:, None]) / s
        ee_rel = torch.cat([(ee[:, :3] - part_c) / s, ee[:, 3:]], -1)
        yp = self.part_head(torch.cat([self.part_net(loc_p), q, ee_rel], -1))
        yc = self.contact_head(torch.cat([self.contact_net(loc_c), q], -1))
        return yp[:, :3] * s * 0.2, yp[:, 3:], yc * s * 0.2


class QueryCentricEncoder(nn.Module):
    """The encoder with its normalisers (kept outside the network, saved with checkpoints).

    ``normalizers``: ``points`` (3,), ``ee`` (10,), ``target`` (3 + rot_dim + 3,).
    """

    kind = "qdp-encoder"

    def __init__(self, cfg: EncoderConfig, n_skills: int, n_parts: int, n_contacts: int,
                 normalizers: dict[str, Normalizer]):
        super().__init__()
        self.cfg = cfg
        self.net = EncoderNet(cfg, n_skills, n_parts, n_contacts)
        self.rot_dim = rot_dim(cfg.rotation)
        self.refiner = Refiner(cfg, n_skills, n_parts, n_contacts, self.rot_dim) if cfg.refine else None
        missing = {"points", "ee", "target"} - set(normalizers)
        if missing:
            raise ValueError(f"encoder normalisers missing {sorted(missing)}")
        self.normalizers = normalizers
        w = np.concatenate([np.full(3, cfg.alpha), np.full(self.rot_dim, cfg.beta), np.full(3, cfg.gamma)])
        self.register_buffer("loss_weights", torch.as_tensor(w, dtype=torch.float32), persistent=False)

    def export_meta(self) -> dict:
        n = self.net
        return {"config": asdict(self.cfg), "n_skills": n.n_skills, "n_parts": n.n_parts, "n_contacts": n.n_contacts,
                "normalizers": {k: v.state_dict() for k, v in self.normalizers.items()}}

    @classmethod
    def from_meta(cls, meta: dict) -> "QueryCentricEncoder":
        cfg = from_dict(EncoderConfig, meta["config"])
        nz = {k: Normalizer.from_state_dict(v) for k, v in meta["normalizers"].items()}
        return cls(cfg, meta["n_skills"], meta["n_parts"], meta["n_contacts"], nz)

    def check_query(self, query: torch.Tensor) -> None:
        n = self.net
        if query.dim() != 2 or query.shape[1] != 3:
            raise ValueError(f"query must be (B, 3) [skill, part, contact], got shape {tuple(query.shape)}")
        if (query[:, 0] < 0).any() or (query[:, 0] >= n.n_skills).any():
            raise ValueError(f"skill id out of range 0..{n.n_skills - 1}: {query[:, 0].tolist()}")
        if (query[:, 1] < 0).any() or (query[:, 1] >= n.n_parts).any():
            raise ValueError(f"part id out of range 0..{n.n_parts - 1} for this furniture: {query[:, 1].tolist()}")
        if (query[:, 2] < -1).any() or (query[:, 2] >= n.n_contacts).any():
            raise ValueError(f"contact id out of range -1..{n.n_contacts - 1} for this furniture: {query[:, 2].tolist()}")

    def _net(self, points: torch.Tensor, ee: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got shape {tuple(points.shape)}")
        if ee.shape != (points.shape[0], EE_DIM):
            raise ValueError(f"ee state must be ({points.shape[0]}, {EE_DIM}), got shape {tuple(ee.shape)}")
        self.check_query(query)
        nz = self.normalizers
        return self.net(nz["points"].normalize(points), nz["ee"].normalize(ee), query.long())

    def _select(self, y: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        """W/o query: read the queried part's and contact's slots out of the joint estimate."""
        if self.cfg.query:
            return y
        P, C, r = self.net.n_parts, self.net.n_contacts, self.rot_dim
        parts = y[:, : P * (3 + r)].view(-1, P, 3 + r)
        contacts = y[:, P * (3 + r):].view(-1, C, 3)
        b = torch.arange(len(y), device=y.device)
        return torch.cat([parts[b, query[:, 1]], contacts[b, query[:, 2].clamp_min(0)]], dim=-1)

    def _joint_loss(self, pred: torch.Tensor, batch: dict) -> torch.Tensor:
        P, C, r = self.net.n_parts, self.net.n_contacts, self.rot_dim
        nz = self.normalizers["target"]
        lo, sc = nz.offset.to(pred), nz.scale.to(pred)
        parts = torch.cat([batch["all_part_pos"], batch["all_part_rot"]], -1) * sc[: 3 + r] + lo[: 3 + r]
        contacts = batch["all_contact_pos"] * sc[3 + r:] + lo[3 + r:]
        w = self.loss_weights
        e_p = ((pred[:, : P * (3 + r)].view(-1, P, 3 + r) - parts) ** 2 * w[: 3 + r]).sum(-1).mean(-1)
        e_c = ((pred[:, P * (3 + r):].view(-1, C, 3) - contacts) ** 2 * w[3 + r:]).sum(-1).mean(-1)
        return (e_p + e_c).mean()

    def to_frame(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """In the ``ee`` frame, points and positions are taken relative to the end-effector
        position (rotation stays in the world frame): the network then regresses offsets from
        the hand, which a max-pooled feature localises far better than absolute coordinates."""
        if self.cfg.frame == "world":
            return batch
        o = batch["ee"][:, :3]
        out = dict(batch)
        out["points"] = batch["points"] - o[:, None]
        for k in ("part_pos", "contact_pos"):
            if k in batch:
                out[k] = batch[k] - o
        for k in ("all_part_pos", "all_contact_pos"):
            if k in batch:
                out[k] = batch[k] - o[:, None]
        return out

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        batch = self.to_frame(batch)
        raw = self._net(batch["points"], batch["ee"], batch["query"])
        pred = self._select(raw, batch["query"].long())
        target = self.normalizers["target"].normalize(
            torch.cat([batch["part_pos"], batch["part_rot"], batch["contact_pos"]], dim=-1))
        err = (pred - target) ** 2 * self.loss_weights
        err[:, -3:] = err[:, -3:] * batch["contact_mask"][:, None]
        loss = err.sum(-1).mean() if self.cfg.query else self._joint_loss(raw, batch)
        coarse = self.split(self.normalizers["target"].unnormalize(pred))
        out = coarse
        metrics = {}
        if self.refiner is not None:
            out = self._refine(batch["points"], batch["ee"], batch["query"].long(), pred, coarse)
            s = 0.01  # refinement loss on positions in cm, Huber (linear beyond 1 cm)
            w = self.loss_weights
            m = batch["contact_mask"]
            rot_t = target[:, 3:3 + self.rot_dim]

            def huber(x):
                return F.smooth_l1_loss(x, torch.zeros_like(x), reduction="none", beta=1.0).sum(-1)

            l2 = (w[0] * huber((out["part_pos"] - batch["part_pos"]) / s)
                  + w[3] * (out["_rot_n"] - rot_t).square().sum(-1)
                  + w[-1] * huber((out["contact_pos"] - batch["contact_pos"]) / s) * m)
            loss = loss + l2.mean()
            with torch.no_grad():
                metrics["coarse_part_pos_mm"] = float((coarse["part_pos"] - batch["part_pos"]).norm(dim=-1).mean() * 1000)
        with torch.no_grad():
            pos_mm = (out["part_pos"] - batch["part_pos"]).norm(dim=-1).mean() * 1000
            m = batch["contact_mask"]
            c_mm = ((out["contact_pos"] - batch["contact_pos"]).norm(dim=-1) * m).sum() / m.sum().clamp_min(1) * 1000
        return loss, {"loss": loss.item(), "part_pos_mm": float(pos_mm), "contact_pos_mm": float(c_mm), **metrics}

    def _refine(self, points, ee, query, pred_n, coarse) -> dict[str, torch.Tensor]:
        """Second stage around the (detached, while training jittered) coarse estimates."""
        pc, cc = coarse["part_pos"].detach(), coarse["contact_pos"].detach()
        if self.training and self.cfg.refine_center_noise > 0:
            pc = pc + torch.randn_like(pc) * self.cfg.refine_center_noise
            cc = cc + torch.randn_like(cc) * self.cfg.refine_center_noise
        dp, drot, dc = self.refiner(points, ee, query, pc, cc)
        r = self.rot_dim
        rot_n = pred_n[:, 3:3 + r].detach() + drot
        nz = self.normalizers["target"]
        rot = (rot_n - nz.offset[3:3 + r].to(rot_n)) / nz.scale[3:3 + r].to(rot_n)
        return {"part_pos": pc + dp, "part_rot": rot, "contact_pos": cc + dc, "_rot_n": rot_n}

    def split(self, y: torch.Tensor) -> dict[str, torch.Tensor]:
        r = self.rot_dim
        return {"part_pos": y[:, :3], "part_rot": y[:, 3:3 + r], "contact_pos": y[:, 3 + r:]}

    @torch.no_grad()
    def estimate(self, points: torch.Tensor, ee: torch.Tensor, query: torch.Tensor) -> dict[str, torch.Tensor]:
        """Estimated ``part_pos (B, 3)`` m, ``part_rot (B, rot_dim)``, ``contact_pos (B, 3)`` m."""
        b = self.to_frame({"points": points, "ee": ee})
        y = self._select(self._net(b["points"], ee, query), query.long())
        out = self.split(self.normalizers["target"].unnormalize(y))
        if self.refiner is not None:
            out = self._refine(b["points"], ee, query.long(), y, out)
            out.pop("_rot_n")
        if self.cfg.frame == "ee":
            out["part_pos"] = out["part_pos"] + ee[:, :3]
            out["contact_pos"] = out["contact_pos"] + ee[:, :3]
        return out
