"""The learned game predictor (paper Sec. III-B) and its DAgger training.

- :mod:`.learned` - :class:`~.learned.LearnedPolicy`: features, the networks, the
  out-of-domain fallback to the exact game;
- :mod:`.training_data` - DAgger data (12) `eq:dataset_aggregation`, labels from the exact
  game (8)-(11);
- :mod:`.training` - the training loop; :mod:`.model_card` - the card shipped with the
  models (``lfgc_opt.models``).
"""
