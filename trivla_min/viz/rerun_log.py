"""An episode as a rerun recording (``.rrd``), written to disk without a viewer.

Entity paths, on the timeline ``step`` (t = 0 .. L-1) of an
:class:`~trivla_min.data.episode_log.EpisodeLog`::

    /instruction             TextDocument (static): task, instruction, variation, source, result
    /camera/static           Image s_t^static (upright, as the policy sees it)
    /camera/wrist            Image s_t^wrist
    /state/<name>            Scalars q_t: hand_x, hand_y, hand_z, gripper_open
    /action/<name>           Scalars a_t: dx, dy, dz, grip
    /success                 Scalars 0/1 (env success after a_t)
    /ee/executed             LineStrips3D q_0[:3] .. q_t[:3] (blue): where the hand really went
    /ee/hand                 Points3D q_t[:3]
    /ee/predicted            LineStrips3D of each predicted chunk's path (orange), logged at the
                             step it was predicted: the plan stays on screen until the next one
    /ee/chunks/t<step>       the same paths, one entity each (light orange): every chunk so far
                             stays visible beside the executed path
    /features/system3        Image: System 3's one-step features F_p as RGB (PCA), when logged
    /prediction/<view>       Image: the full-denoising predicted frames side by side, when logged
    /scene/<geom>            Mesh3D of every visible MuJoCo geom (static) with its Transform3D
                             per step (only for geoms that move), when the log has sim_state

``record_rrd(log, path)`` writes the file with a default blueprint (:func:`blueprint`): camera
views and features on the left, the 3-D scene with executed and predicted paths in the middle,
state and action plots and the instruction on the right. Open it with ``rerun FILE.rrd``.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np

from trivla_min.sim.embodiment import ACTION_NAMES, STATE_NAMES
from trivla_min.viz.viser_app import EpisodeScene

EXECUTED_RGB = (40, 110, 230)
PREDICTED_RGB = (250, 140, 20)
PAST_RGB = (250, 190, 120)  # earlier chunks, kept on screen next to the executed path
APP_ID = "trivla-min"


def _names(prefix: str, n: int, names: tuple[str, ...]) -> list[str]:
    return [f"{prefix}/{names[i] if i < len(names) else f'dim{i}'}" for i in range(n)]


def entity_paths(log) -> list[str]:
    """The entity paths :func:`record_rrd` writes for ``log`` (scene meshes not listed)."""
    paths = ["/instruction", "/camera/static", "/camera/wrist", "/success", "/ee/executed", "/ee/hand"]
    paths += _names("/state", len(log.state[0]), STATE_NAMES) + _names("/action", len(log.action[0]), ACTION_NAMES)
    if log.predicted_paths:
        paths.append("/ee/predicted")
    if log.feature_images:
        paths.append("/features/system3")
    views = sorted({v for frames in log.predicted_frames.values() for v in frames})
    paths += [f"/prediction/{v}" for v in views]
    return paths


def blueprint(log):
    """The default layout: views | 3-D scene | plots and text."""
    import rerun.blueprint as rrb

    left = [
        rrb.Spatial2DView(origin="/camera/static", name="static view"),
        rrb.Spatial2DView(origin="/camera/wrist", name="wrist view"),
    ]
    if log.feature_images:
        left.append(rrb.Spatial2DView(origin="/features", name="System 3 one-step features (PCA)"))
    for v in sorted({v for frames in log.predicted_frames.values() for v in frames}):
        left.append(rrb.Spatial2DView(origin=f"/prediction/{v}", name=f"full denoising: {v}"))
    middle = rrb.Spatial3DView(
        origin="/",
        contents=["/ee/**", "/scene/**"],
        name="hand: executed (blue) vs predicted (orange)",
        eye_controls=rrb.EyeControls3D(position=(1.0, 0.0, 0.7), look_target=(0.0, 0.65, 0.1), eye_up=(0, 0, 1)),
    )
    right = rrb.Vertical(
        rrb.TimeSeriesView(origin="/state", name="state q_t"),
        rrb.TimeSeriesView(origin="/action", name="action a_t"),
        rrb.TextDocumentView(origin="/instruction", name="episode"),
        row_shares=[2, 2, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left), middle, right, column_shares=[1, 2, 1.3]),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )


def _summary(log) -> str:
    first = log.first_success
    result = f"success at step {first}" if first is not None else "no success"
    lines = [
        f"# {log.task}",
        f"**instruction:** {log.instruction}",
        f"**variation:** {log.variation}  **source:** {log.source}  **steps:** {len(log)}",
        f"**result:** {result}",
    ]
    lines += [f"- {k}: {v}" for k, v in log.meta.items()]
    return "\n\n".join(lines)


def record_rrd(log, path: str | Path, scene: bool = True, recording_id: str | None = None) -> Path:
    """Write ``log`` to ``path`` (.rrd) with the default blueprint; no viewer is spawned.

    ``scene``: also log the MuJoCo geoms, posed at every step (needs ``log.sim_state``; about
    1-2 MB more for a MetaWorld scene). Returns the path."""
    import rerun as rr

    log.check()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id or str(uuid.uuid4()), send_properties=False)
    rec.save(path, default_blueprint=blueprint(log))
    n = len(log)
    steps = np.arange(n)
    step_col = rr.TimeColumn("step", sequence=steps)

    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("/instruction", rr.TextDocument(_summary(log), media_type=rr.MediaType.MARKDOWN), static=True)
    _send_series(rec, log, step_col)
    sc, moving_idx = _log_scene(rec, log) if scene and log.sim_state else (None, None)
    path_xyz = log.ee_path()  # (L, 3)

    for t in range(n):
        rec.set_time("step", sequence=t)
        _log_step(rec, log, t, path_xyz)
        if sc is not None:
            for i in moving_idx:
                rec.log(f"/scene/{sc.geoms[i].name}",
                        rr.Transform3D(translation=sc.pos[t, i], quaternion=_xyzw(sc.wxyz[t, i])))  # fmt: skip
    rec.flush()
    rec.disconnect()
    return path


def _send_series(rec, log, step_col) -> None:
    """Log state, action and success as time series, one column per dimension."""
    import rerun as rr

    # Time series, one column per dimension (send_columns: one chunk per series, not L logs).
    for prefix, names, rows in (("/state", STATE_NAMES, log.state), ("/action", ACTION_NAMES, log.action)):
        values = np.stack(rows).astype(np.float64)  # (L, D)
        for d, entity in enumerate(_names(prefix, values.shape[1], names)):
            rec.log(entity, rr.SeriesLines(names=entity.rsplit("/", 1)[1]), static=True)
            rec.send_columns(entity, indexes=[step_col], columns=rr.Scalars.columns(scalars=values[:, d]))
    rec.log("/success", rr.SeriesPoints(markers="circle", marker_sizes=2.0), static=True)
    rec.send_columns("/success", indexes=[step_col], columns=rr.Scalars.columns(scalars=np.asarray(log.success, float)))


def _log_scene(rec, log) -> tuple[EpisodeScene, np.ndarray]:
    """Log every MuJoCo geom's mesh (static), and the pose of those that never move; return (scene, moving geoms)."""
    import rerun as rr

    sc = EpisodeScene(log)
    moving = sc.moving()
    for i, g in enumerate(sc.geoms):
        entity = f"/scene/{g.name}"
        rgba = (np.clip(g.rgba, 0, 1) * 255).round().astype(np.uint8)
        rec.log(entity, rr.Mesh3D(vertex_positions=g.vertices, triangle_indices=g.faces, albedo_factor=rgba),
                static=True)  # fmt: skip
        if not moving[i]:
            rec.log(entity, rr.Transform3D(translation=sc.pos[0, i], quaternion=_xyzw(sc.wxyz[0, i])), static=True)
    return sc, np.flatnonzero(moving)


def _log_step(rec, log, t: int, path_xyz: np.ndarray) -> None:
    """Log step t: camera images, executed path and hand, and the plan, features, predicted frames made at t."""
    import rerun as rr

    rec.log("/camera/static", rr.Image(log.static[t]))
    rec.log("/camera/wrist", rr.Image(log.wrist[t]))
    rec.log("/ee/executed", rr.LineStrips3D([path_xyz[: t + 1]], colors=[EXECUTED_RGB], radii=0.004))
    rec.log("/ee/hand", rr.Points3D(path_xyz[t : t + 1], colors=[EXECUTED_RGB], radii=0.008))
    if t in log.predicted_paths:
        plan = log.predicted_paths[t]
        rec.log("/ee/predicted", rr.LineStrips3D([plan], colors=[PREDICTED_RGB], radii=0.005))
        rec.log(f"/ee/chunks/t{t:04d}", rr.LineStrips3D([plan], colors=[PAST_RGB], radii=0.003))
    if t in log.feature_images:
        rec.log("/features/system3", rr.Image(log.feature_images[t]))
    for view, frames in log.predicted_frames.get(t, {}).items():
        tiled = np.concatenate(list(frames), axis=1)  # (H, T*W, 3)
        rec.log(f"/prediction/{view}", rr.Image(tiled))


def _xyzw(wxyz: np.ndarray) -> list[float]:
    w, x, y, z = (float(v) for v in wxyz)
    return [x, y, z, w]


# ---------------------------------------------------------------------------------------------
# Reading a recording back (tests, sanity checks): entity paths and steps per entity
# ---------------------------------------------------------------------------------------------


def read_rrd_summary(path: str | Path) -> dict[str, dict]:
    """{entity path: {"rows": n, "steps": sorted set of step values, "static": bool}} of the
    first recording in ``path``, read with ``rerun.chunk.RrdReader`` (rerun 0.41 has no
    ``rerun.dataframe``)."""
    import rerun.chunk as rc

    out: dict[str, dict] = {}
    for chunk in rc.RrdReader(str(path)).stream():
        e = out.setdefault(chunk.entity_path, {"rows": 0, "steps": set(), "static": False})
        e["rows"] += chunk.num_rows
        if chunk.is_static:
            e["static"] = True
            continue
        if "step" in chunk.timeline_names:
            batch = chunk.to_record_batch()
            col = batch.column(batch.schema.get_field_index("step"))
            e["steps"].update(int(v) for v in col.to_pylist())
    return out
