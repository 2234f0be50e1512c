"""Where the equinox stage goes wrong on the bench's synthetic equinox scenes (issue 5's target).

For each latitude, the scene of ``bench_outdoor.py`` (96 px composite, 24 frames, texture,
several body colours, shiny, sky, bounce, cast shadows, air mass, noise) goes through
`run_outdoor`; against the renderer's truth this prints

* per object (0 big sphere, 1 upright cylinder, 2 small sphere, 3 ground): coverage, MAE, the
  pixels on the wrong candidate (the mirror about the path plane closer to the truth by > 2 deg)
  and the equinox flags of the unknown ones;
* "best of mirror": the MAE if every wrong candidate were flipped (what the choice costs
  against what the magnitude |n_p| costs);
* per piece (the equinox stage's integrability region x material segment, >= 15 px): the share
  of its pixels whose truth is candidate 1, what it chose and what decided it, the region's
  integrability margin, the segment's albedo source and albedo / truth (``|m| / |n_perp|`` of
  the true normal).

``--oracle-albedo`` replaces the segment albedo of every curved pixel by the truth's
``|m| / |n_perp|`` (a diagnostic only: what the choice and the magnitude would be with the
right albedo). ``--maps DIR`` writes a PNG per scene (right / wrong / unknown / ground prior,
the kernel's regions, the candidates' separation).

Usage: ``python bench/equinox_diagnosis.py [--lat 0 40 65] [--seeds 7 8] [--oracle-albedo]
[--maps DIR]``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from solargonio import albedo, synth  # noqa: E402
from solargonio.albedo import EquinoxFlag, _pieces  # noqa: E402
from solargonio.outdoor import input_from_scene, run_outdoor  # noqa: E402


def _ang(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def _mirror(n, pole):
    return n - 2.0 * (n @ pole)[..., None] * pole


def bench_scene(lat: float, size: int = 96, seed: int = 7):
    """The equinox scene of ``bench_outdoor.py`` at latitude ``lat`` (scene seed ``seed``)."""
    return synth.sun_path_scene(
        latitude_deg=lat,
        longitude_deg=0.0,
        date="2026-03-20",
        n_frames=24,
        size=(size, size),
        texture=True,
        multicolor=True,
        material="shiny",
        sky=True,
        ground_bounce=True,
        cast_shadows=True,
        airmass=True,
        noise=0.005,
        seed=seed,
    )


def run(lat: float, oracle_albedo: bool, maps: Path | None, seed: int = 7) -> None:
    sc = bench_scene(lat, seed=seed)
    captured = {}
    stage, seg_albedo = albedo.equinox_stage, albedo._segment_albedo

    def capture(*a, **k):
        captured["eq"] = stage(*a, **k)
        return captured["eq"]

    def oracle(mag, mhat, c, var_c, ok, material, segment, pole, *a, **k):
        alb, rp, rm, table = seg_albedo(mag, mhat, c, var_c, ok, material, segment, pole, *a, **k)
        t = sc.normals
        t_perp = np.linalg.norm(t - (t @ pole)[..., None] * pole, axis=-1)
        curved = ok & (t_perp > 0.3) & ~np.isfinite(rp)
        return np.where(curved, mag / np.maximum(t_perp, 0.3), alb), rp, rm, table

    albedo.equinox_stage = capture
    if oracle_albedo:
        albedo._segment_albedo = oracle
    try:
        res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    finally:
        albedo.equinox_stage, albedo._segment_albedo = stage, seg_albedo
    eq = captured["eq"].result
    n, truth, mask, pole = res.normals, sc.normals, sc.mask, res.geometry.pole
    fin = mask & np.all(np.isfinite(n), -1)
    e, em = _ang(n, truth), _ang(_mirror(n, pole), truth)
    wrong = fin & (em + 2.0 < e)
    amb = np.asarray(res.fit.ambiguous) & fin
    far = _ang(n, _mirror(n, pole)) > 5.0
    right = ((e <= em) | ~far)[amb].mean() if amb.any() else float("nan")
    tag = " (oracle albedo)" if oracle_albedo else ""
    print(
        f"\n=== lat {lat:g} equinox seed {seed}{tag}: MAE {e[fin].mean():.2f}, coverage "
        f"{fin.sum() / mask.sum():.3f}, right {right:.3f}; wrong candidate {wrong.sum()} px "
        f"({e[wrong].mean() if wrong.any() else 0:.1f} deg); best of mirror "
        f"{np.minimum(e, em)[fin].mean():.2f}"
    )
    oid = sc.object_id
    for o in np.unique(oid[mask]):
        s = mask & (oid == o)
        f = s & fin
        unk = s & ~fin
        cnt = {x.name: int((unk & ((eq.flags & x) != 0)).sum()) for x in EquinoxFlag}
        cnt = {k: v for k, v in cnt.items() if v}
        print(
            f"  object {o}: {s.sum()} px, coverage {f.sum() / s.sum():.3f}, MAE "
            f"{e[f].mean() if f.any() else float('nan'):.2f}, wrong {(wrong & s).sum()}, "
            f"ground prior {(np.asarray(eq.ground) & s).sum()}; unknown by flag {cnt}"
        )
    if eq.resolution is None:
        return
    rep = eq.report
    planar = (eq.flags & EquinoxFlag.PLANAR) != 0
    pieces = _pieces(
        eq.ambiguous, np.asarray(eq.resolution.regions), eq.segment, planar & eq.ambiguous
    )
    e1, e2 = _ang(eq.n1, truth), _ang(eq.n2, truth)
    t_perp = np.linalg.norm(truth - (truth @ pole)[..., None] * pole, axis=-1)
    true_rho = np.linalg.norm(eq.fit.m, axis=-1) / np.maximum(t_perp, 1e-3)
    seg_rows = {r["segment"]: r for r in rep["segments"]}
    margins = {int(r["label"]): float(r["margin"]) for r in eq.resolution.region_table}
    print("  pieces >= 15 px: truth-1 share, chose 1 share, returned, decided by, margin, source")
    for row in rep["region_decisions"]:
        if row["pixels"] < 15:
            continue
        sel = pieces == row["piece"]
        ret = np.all(np.isfinite(n[sel]), -1)
        chose1 = (_ang(n[sel], eq.n1[sel]) < _ang(n[sel], eq.n2[sel]))[ret]
        sr = seg_rows.get(row["segment"], {})
        ratio = sr.get("albedo", float("nan")) / float(np.nanmedian(true_rho[sel]))
        print(
            f"    piece {row['piece']:3d} object {np.bincount(oid[sel].clip(0)).argmax()} "
            f"region {row['region']:3d} segment {row['segment']:3d} {row['pixels']:4d} px: "
            f"truth1 {(e1[sel] < e2[sel]).mean():.2f} chose1 "
            f"{chose1.mean() if chose1.size else float('nan'):.2f} returned {ret.mean():.2f} "
            f"by {row['decided_by'][:28]!r} margin {margins.get(row['region'], float('nan')):.2f} "
            f"{sr.get('source', '')[:12]!r} albedo/truth {ratio:.2f}"
        )
    if maps is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        cat = np.zeros(mask.shape)
        cat[mask] = 1
        cat[fin] = 2
        cat[wrong] = 3
        cat[np.asarray(eq.ground) & fin] = 4
        fig, ax = plt.subplots(1, 3, figsize=(12, 4))
        ax[0].imshow(cat, cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
        ax[0].set_title("unknown (orange) right (green) wrong (red) ground prior (purple)")
        reg = np.asarray(eq.resolution.regions).astype(float)
        reg[reg <= 0] = np.nan
        ax[1].imshow(reg % 20, cmap="tab20", interpolation="nearest")
        ax[1].set_title("integrability regions")
        sep = _ang(np.nan_to_num(eq.n1), np.nan_to_num(eq.n2))
        im = ax[2].imshow(np.where(mask, sep, np.nan), vmin=0, vmax=60)
        ax[2].set_title("angle(n1, n2) [deg]")
        plt.colorbar(im, ax=ax[2])
        maps.mkdir(parents=True, exist_ok=True)
        out = maps / f"equinox_lat{lat:g}_seed{seed}{'_oracle' if oracle_albedo else ''}.png"
        fig.savefig(out, dpi=80)
        print(f"  map: {out}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lat", type=float, nargs="+", default=[0.0, 40.0, 65.0])
    ap.add_argument("--oracle-albedo", action="store_true")
    ap.add_argument("--maps", type=Path, default=None)
    ap.add_argument(
        "--seeds", type=int, nargs="+", default=[7], help="scene seeds (texture, noise)"
    )
    args = ap.parse_args()
    for lat in args.lat:
        for seed in args.seeds:
            run(lat, args.oracle_albedo, args.maps, seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
