"""Controllers: the image encoder, the controller table and networks, the loss, loaded policies.

- :mod:`pih.policies.registry`: :class:`~pih.policies.registry.ControllerSpec` and the table of
  the paper's seven controllers plus ``eef`` (no torch import).
- :mod:`pih.policies.resnet`: ResNet18 in torchvision's layout with ``torch.nn`` alone.
- :mod:`pih.policies.encoders`: ResNet18 trunk and the ``sim`` / ``ssl`` / ``imagenet`` / ``random`` / file weights.
- :mod:`pih.policies.encoder_store`: a frozen encoder stored once by content (``<sha256>.safetensors``).
- :mod:`pih.policies.controllers`: the networks built from a spec, normalisation included
  (:mod:`pih.policies.conditioning`: the input clamp; :mod:`pih.policies.concat_linear`: the head's first layer).
- :mod:`pih.policies.losses`: the multi-step-ahead loss (paper eq. 2) and its windows.
- :mod:`pih.policies.chunking`: action chunks and their execution (temporal ensemble, receding horizon).
- :mod:`pih.policies.policy`: :class:`~pih.policies.policy.Policy`, a run folder loaded to act.
- :mod:`pih.policies.pretrain`, :mod:`pih.policies.pretrain_ssl`: pre-training of the ``sim`` and ``ssl`` encoder weights.

Importing this package does nothing; import the module you need.
"""
