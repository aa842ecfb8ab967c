"""Baselines, evaluation protocol and reports (no bpy).

Modules:

* ``episodes``: the per-step episode record, its JSON-lines results files and the metrics (accuracy, #steps,
  the accuracy-versus-step-limit curve);
* ``baselines``: No-movement, Turn-around, Camera-descent (t+1, t+2), Scene-descent and Random as policies over
  ``ActiveLocalization-v0``; ``planner``: the geodesic planner of Scene-descent;
* ``markov``: Markov localisation and active Markov localisation on a discrete (x, y, yaw) belief;
* ``learned``: an exported PPO policy (``policy.agent.train.load_policy``) as a method; ``methods``: every method by name;
* ``protocol``: seeded, parallel, resumable runs over the stored test starts;
* ``variants``: the sparse-basis-stream variants of scenes;
* ``report``: writes the report (HTML, Markdown, JSON and CSV) from ``report_results`` (the results folder
  loaded), ``report_metrics`` (its numbers and paired differences), ``report_tables``, ``report_findings``
  (its sentences: the gap to the paper, diagnostics, cost) and ``report_plots`` (matplotlib figures);
* ``results_summary``: the committed form of an evaluation (``summary.json`` per stop rule and mode, the
  report's Markdown);
* ``cli``: ``make eval`` / ``aclkit eval``; ``oracle_scene``: a rule-made scene for the harness's own tests.
"""
