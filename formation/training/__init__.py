"""What the DDPG recipe (``recipes/ddpg_formation.py``) is built from: its typed schema
(:mod:`~formation.training.schema`), the learners (:mod:`~formation.training.learner`) with
their losses (:mod:`~formation.training.losses`) and the classical teacher's labels
(:mod:`~formation.training.teacher`), the collectors (:mod:`~formation.training.collectors`:
in process, K processes or a Ray cluster), the training loop (:mod:`~formation.training.loop`),
the run's state and checkpoints (:mod:`~formation.training.checkpointing`), the run budget
(:mod:`~formation.training.budget`) and the report (:mod:`~formation.training.report`)."""
