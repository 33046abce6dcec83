"""Every method of every frame waiting, refined together (issue 15): batched passes over the frame memo.

:func:`solve_frames` runs each frame's methods (closures calling :func:`lps.pose.solve`) in the collect mode
of :mod:`lps.pose.memo`: a method stops at the first Levenberg-Marquardt refinement that is not solved yet
(RPnP's polish, the ML starts, a closed form's ML point, the likelihood profile of the honest covariance)
and queues its rows; the rows queued by all methods of all frames are solved in one vectorised call
(:func:`lps.pose.memo.run_requests`); the methods run again and get further. A frame of the default six
methods needs four such passes (RPnP polish -> ML starts -> profiles -> done), so its eight sequential
refinements become three vectorised ones, and frames of different receivers share them too.

The decisions are the solvers' own (nothing here chooses a start, a candidate or a status): the last pass of
each method is :func:`lps.pose.solve` itself with every refinement already in the memo (a pass that queued
rows is never taken as the answer, even if some handler on the way caught the :class:`~lps.pose.memo.Deferred`). Frames of one
receiver must go in order (a method's prior is its previous fix), so a batch holds at most one frame per
receiver; :meth:`lps.pipeline.PoseStage.process_many` forms the rounds.
"""

from __future__ import annotations

from collections.abc import Callable

from lps.pose import memo

__all__ = ["solve_frames"]

BATCHED = None     # solve_frames' default for ``batched`` (None: by the backend)
MAX_PASSES = 12   # a frame of the six default methods needs 4; the rest is computed directly


def solve_frames(jobs: list[tuple[dict, dict[str, Callable]]], stats: dict | None = None,
                 batched: bool | None = None) -> list[dict]:
    """Run every frame's method closures with their refinements batched (module doc).

    Parameters
    ----------
    jobs : one (memo dict, {method: closure}) per frame; each closure returns its method's result and is
        run with that frame's memo active (:func:`lps.pose.memo.use`), in the order given, from the pass
        given by its attribute ``first_pass`` (default 1: a closure that is costly to start again can wait
        for the refinements every method needs first).
    stats : optional dict that receives ``passes`` and ``rows`` (refinement rows solved in batches).
    batched : run the collect passes (True) or every frame's methods straight through with its memo (False;
        the same results). Default: passes only with the numpy backend (``lps.pose.fast.BACKEND``); with the
        compiled kernels a refinement row costs microseconds and re-running the methods' Python in every
        pass costs more than the batches save (lps bench: default six 18 ms sequential, 28 ms in passes).

    Returns
    -------
    One {method: result} per frame, in the jobs' order.
    """
    batched = BATCHED if batched is None else batched
    if batched is None:
        from lps.pose import fast

        batched = fast.BACKEND == "numpy"
    results = [dict() for _ in jobs]
    todo = [dict(fns) for _, fns in jobs]
    passes = rows = 0
    if not batched:
        todo = [dict(sorted(t.items(), key=lambda kv: getattr(kv[1], "first_pass", 1))) for t in todo]
    # one method of one frame has nothing to share a batch with: it runs straight through (no passes)
    while batched and any(todo) and passes < MAX_PASSES and sum(len(t) for t in todo) > 1:
        passes += 1
        requests: list = []
        progress = False
        with memo.collect(requests):
            for (m, _), left, res in zip(jobs, todo, results):
                with memo.use(m):
                    for name in list(left):
                        if passes < getattr(left[name], "first_pass", 1):
                            continue
                        n0 = len(requests)
                        try:
                            r = left[name]()
                        except memo.Deferred:
                            continue
                        if len(requests) > n0:   # a deferral caught on the way out: not an answer yet
                            continue
                        res[name] = r
                        del left[name]
                        progress = True
        if not requests and not progress:
            break
        rows += memo.run_requests(requests)
    for (m, _), left, res in zip(jobs, todo, results):   # whatever still waits: computed directly
        with memo.use(m):
            for name, fn in left.items():
                res[name] = fn()
    if stats is not None:
        stats["passes"] = stats.get("passes", 0) + passes
        stats["rows"] = stats.get("rows", 0) + rows
    return results
