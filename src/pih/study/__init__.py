"""The study: the paper's ablation as a cached task graph, its executors and its report.

- :mod:`pih.study.presets`: named sizes (smoke, quick, paper, thorough) -> :class:`~pih.study.presets.StudySettings`.
- :mod:`pih.study.paper_table`: the paper's Table 2 and its network IDs.
- :mod:`pih.study.remedies`: the remedy rows (DAgger, DART, input clipping, shift augmentation, chunking, ...).
- :mod:`pih.study.tasks`: tasks, content-addressed keys, the done-marker store.
- :mod:`pih.study.executors`: local process pool and Ray.
- :mod:`pih.study.stats`: intervals, paired effects, McNemar, verdicts (no plotting, no files).
- :mod:`pih.study.questions`, :mod:`pih.study.failures`: the paired questions; failure classes.
- :mod:`pih.study.report`, :mod:`pih.study.remedy_report`: tables, figures.
- :mod:`pih.study.report_html`, :mod:`pih.study.playback`: the HTML page and its replayed episodes.
- :mod:`pih.study.pipeline`: ``pih reproduce`` end to end; :mod:`pih.study.sweep`: ``pih sweep``.
- :mod:`pih.study.compare`, :mod:`pih.study.compare_evals`: ``pih compare`` of studies or evaluation records.

Importing this package does nothing; import the module you need.
"""
