"""Code that runs inside the worker processes (never in the API process), one module per kind:
`job_process` (the job worker loop) running `slam_job` or `sfm_job`, and `session_process`;
`common` holds what they share.

Two entry points, both started with the multiprocessing *spawn* context and talking to the
server over a `multiprocessing.Pipe`:

`job_process.job_worker_main`
    A long-lived job worker. Messages from the server: `("run", task)`,
    `("cancel", job_id, attempt)` and `("stop",)`.
    Messages to the server: `("ready", pid)`, `("event", job_id, attempt, event)` (progress,
    pose, keyframe and map events), `("viewer", job_id, attempt, url, note)` (the URL of a
    SLAM job's live viewer when it starts; `url` None with `note` "closed" when the viewer is
    closed at the end of the job, or with the reason it could not start) and
    `("finished", job_id, attempt, state, error, fields)`.
    The whole job (reading, pipeline with its GTSAM objects, writing results) happens here;
    so does a SLAM job's live browser viewer (`vslam.viewer.live_viewer`, when the task has
    `live_viewer`; closed when the job ends, however it ends, since the worker is reused) and
    an SfM job (`run_sfm_job`: pycolmap holds the GIL while it matches features, which
    must never stall the API process).
    Results are written into a private folder, zipped, and the folder renamed into place, so
    the server never serves a partial file. Between frames the worker polls its pipe for a
    cancel (or stop) request; it stops everything when its parent process disappears (a
    killed server must not leave orphans finishing jobs that were already written off).

`session_process.session_worker_main`
    One live session: a `Pipeline` fed frame by frame. Request/reply: `("frame", seq, t,
    left_bytes, right_bytes)` -> `("frame", reply)`, `("snapshot", what)` -> `("snapshot",
    payload)`, `("stop",)`.
"""
