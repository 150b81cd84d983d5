"""A whole evaluated chain as a rerun recording (instruction changes on the timeline) and as a
viser 3-D page of the composed scene.

    trivla-min eval-chains --expert --chains 1 --record-rrd runs/chain0.rrd    # then: rerun runs/chain0.rrd
    trivla-min eval-chains --expert --chains 1 --record-html runs/chain0.html  # open in a browser

Entity paths, on the timeline ``step`` (t = 0 .. L-1 over the whole chain)::

    /instruction        TextDocument: the instruction in force at t, re-logged at each subtask start
    /events             TextLog: "subtask k: <name>: <instruction>" at its first step, and its
                        result (success / side effect on <fixture> / out of budget) at its last
    /camera/static      Image s_t^static      /camera/wrist   Image s_t^wrist
    /state/<name>       Scalars q_t           /action/<name>  Scalars a_t
    /subtask            Scalars: index k of the subtask being executed (steps between changes)
    /chain              TextDocument (static): initial state, subtasks, completed count

:class:`ChainRecorder` is the ``on_step`` hook of :func:`trivla_min.experiments.chain_eval.run_chain`.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np

from trivla_min.data.episode_log import EpisodeLog
from trivla_min.sim.embodiment import ACTION_NAMES, STATE_NAMES


class ChainRecorder:
    """Collects what :func:`record_rrd` needs, step by step (``on_step(k, t, obs, action, env)``)."""

    def __init__(self):
        self.static, self.wrist, self.state, self.action, self.subtask = [], [], [], [], []
        self.sim_state: list[np.ndarray] = []  # env.sim_state() before each step (the 3-D scene)
        self.starts: list[tuple[int, int, str]] = []  # (step, k, instruction)
        self.layout: dict = {}  # the scene's fixture layout (ChainEnv.layout) at the first step

    def __call__(self, k: int, t: int, obs: dict, action, env) -> None:
        if t == 0:
            self.starts.append((len(self.state), k, obs["instruction"]))
        if not self.state:
            self.layout = {name: list(v) for name, v in env.layout.items()}
        self.sim_state.append(np.asarray(env.sim_state(), np.float64).copy())
        self.static.append(np.asarray(obs["static"]).copy())
        self.wrist.append(np.asarray(obs["wrist"]).copy())
        self.state.append(np.asarray(obs["state"], np.float64).copy())
        self.action.append(np.asarray(action, np.float64).copy())
        self.subtask.append(k)

    def finish(self, env) -> None:
        """Add the scene after the chain's last action (its views, state and simulator state; a zero
        action, none being executed), so a viewer shows how the last subtask ended: each earlier
        subtask's outcome is already the next one's first step. Call once, after run_chain."""
        if not self.state:
            raise ValueError("finish() before any step: pass the recorder as run_chain(on_step=...) first")
        self.static.append(env.render_view(env.config.static_camera))
        self.wrist.append(env.render_view(env.config.wrist_camera))
        self.state.append(np.asarray(env.robot_state(), np.float64).copy())
        self.action.append(np.zeros(len(self.action[0])))
        self.subtask.append(self.subtask[-1])
        self.sim_state.append(np.asarray(env.sim_state(), np.float64).copy())


def _outcome(res: dict) -> str:
    if res["success"]:
        return "success"
    return f"side effect on {', '.join(res['side_effects'])}" if res["side_effects"] else "out of budget"


def chain_episode_log(rec_steps: ChainRecorder, record: dict):
    """One EpisodeLog of the whole chain: every step's views, state, action and simulator state;
    ``success`` True at the last step of each completed subtask; ``meta["segments"]`` lists each
    subtask's first step, name, instruction and outcome, ``meta["layout"]`` the scene's layout."""
    if not rec_steps.state:
        raise ValueError("the chain recorder holds no steps: was it passed as run_chain(on_step=...)?")
    segments, done_at = [], set()
    for (start, _k, text), res in zip(rec_steps.starts, record["results"]):
        segments.append({"start": start, "steps": res["steps"], "subtask": res["subtask"], "instruction": text,
                         "outcome": _outcome(res)})  # fmt: skip
        if res["success"]:
            done_at.add(start + res["steps"] - 1)
    log = EpisodeLog(
        task="chains",
        instruction=segments[0]["instruction"],
        variation=int(record["index"]),
        source="eval",
        meta={"chain": int(record["index"]), "scene_seed": int(record["scene_seed"]), "layout": rec_steps.layout,
              "initial": record["initial"], "subtasks": list(record["subtasks"]),
              "completed": int(record["completed"]), "segments": segments},
    )  # fmt: skip
    for t in range(len(rec_steps.state)):
        log.append(static=rec_steps.static[t], wrist=rec_steps.wrist[t], state=rec_steps.state[t],
                   action=rec_steps.action[t], success=t in done_at, sim_state=rec_steps.sim_state[t])  # fmt: skip
    return log


def _blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="/camera/static", name="static view"),
                rrb.Spatial2DView(origin="/camera/wrist", name="wrist view"),
            ),  # fmt: skip
            rrb.Vertical(
                rrb.TextDocumentView(origin="/instruction", name="instruction now"),
                rrb.TextLogView(origin="/events", name="subtask changes"),
                rrb.TimeSeriesView(origin="/subtask", name="subtask index"),
                rrb.TextDocumentView(origin="/chain", name="chain"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/state", name="state q_t"),
                rrb.TimeSeriesView(origin="/action", name="action a_t"),
            ),  # fmt: skip
            column_shares=[1, 1.2, 1.2],
        ),
        collapse_panels=True,
    )


def record_rrd(rec_steps: ChainRecorder, record: dict, path: str | Path) -> Path:
    """Write one chain (its steps and its ``run_chain`` record) to ``path`` (.rrd)."""
    import rerun as rr

    if not rec_steps.state:
        raise ValueError("the chain recorder holds no steps: was it passed as run_chain(on_step=...)?")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("trivla-min", recording_id=str(uuid.uuid4()), send_properties=False)
    rec.save(path, default_blueprint=_blueprint())
    step_col = rr.TimeColumn("step", sequence=np.arange(len(rec_steps.state)))
    summary = [
        f"# chain {record['index']} (scene seed {record['scene_seed']})",
        f"**initial:** {record['initial']}",
        f"**completed:** {record['completed']} of {len(record['subtasks'])}",
    ]
    summary += [f"{k + 1}. {s}" for k, s in enumerate(record["subtasks"])]  # fmt: skip
    rec.log("/chain", rr.TextDocument("\n\n".join(summary), media_type=rr.MediaType.MARKDOWN), static=True)
    for prefix, names, rows in (("/state", STATE_NAMES, rec_steps.state), ("/action", ACTION_NAMES, rec_steps.action)):
        values = np.stack(rows)
        for d in range(values.shape[1]):
            entity = f"{prefix}/{names[d]}"
            rec.log(entity, rr.SeriesLines(names=names[d]), static=True)
            rec.send_columns(entity, indexes=[step_col], columns=rr.Scalars.columns(scalars=values[:, d]))
    rec.send_columns("/subtask", indexes=[step_col],
                     columns=rr.Scalars.columns(scalars=np.asarray(rec_steps.subtask, np.float64)))  # fmt: skip
    ends = {}
    for (start, k, _), res in zip(rec_steps.starts, record["results"]):
        ends[start + res["steps"] - 1] = (k, res)
    starts = {s: (k, text) for s, k, text in rec_steps.starts}
    for t in range(len(rec_steps.state)):
        rec.set_time("step", sequence=t)
        if t in starts:
            k, text = starts[t]
            name = record["subtasks"][k]
            rec.log("/instruction", rr.TextDocument(f"**{k + 1}. {name}**\n\n{text}", media_type=rr.MediaType.MARKDOWN))
            rec.log("/events", rr.TextLog(f"subtask {k + 1}: {name}: {text}", level=rr.TextLogLevel.INFO))
        rec.log("/camera/static", rr.Image(rec_steps.static[t]))
        rec.log("/camera/wrist", rr.Image(rec_steps.wrist[t]))
        if t in ends:
            k, res = ends[t]
            what = _outcome(res)
            level = rr.TextLogLevel.INFO if res["success"] else rr.TextLogLevel.WARN
            rec.log("/events", rr.TextLog(f"subtask {k + 1} ({res['subtask']}): {what} after {res['steps']} steps",
                                          level=level))  # fmt: skip
    rec.flush()
    rec.disconnect()
    return path
