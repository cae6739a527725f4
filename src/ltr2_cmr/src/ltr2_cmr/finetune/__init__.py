"""Fine-tuning phase (paper Sec. III-E, Alg. 2): self-assessed drift of a recorded repeat, the
sample library, the self-supervised update of the CMR network, its gate and the route's
checkpoint history.

- :mod:`.config`: the ``finetune:`` section of ``config/ltr2.yaml``.
- :mod:`.drift`: eq. 13 drift per radar frame, sliding windows, the classifier, the decision
  rule and sample selection (numpy only, no ground truth).
- :mod:`.library`: the samples a route keeps across runs (eq. 15).
- :mod:`.losses`: L_geo (eq. 16), L_SSIM (kornia) and the positive samples' anchor term.
- :mod:`.trainer`: the fine-tune itself, its gate and the promotion into the route.
- :mod:`.checkpoints`: which checkpoint a repeat uses (the route's active one unless told
  otherwise), the history, rollback.
- :mod:`.boundary`: fitting the classifier's a, b on labelled runs (Fig. ATE_classify).
"""


class FinetuneError(RuntimeError):
    """Fine-tuning cannot go on; the message is one line and nothing in the route changed."""
