"""Acquisition, and every producer of a dataset: sweep plans and their monotonic passes
(plan), the settling detector (settle), trial outlier rejection (outliers), settle and
measure on a rig (measure), the journaled sweep (journal: the trial journal, runner: the
trials on a GuardedRig, aggregate: the dataset and transients tables, session: the whole
``scp sweep``), and the CSV importer (importer: ``scp import-csv``)."""
