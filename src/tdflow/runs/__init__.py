"""The run layer every study stands on: caches, the row store, artefact files, executors.

Modules, bottom to top (this ``__init__`` imports none of them, so the foundation modules can be used by
the lower layers without pulling in the studies' machinery):

* :mod:`~tdflow.runs.hashing`, :mod:`~tdflow.runs.jsonio`, :mod:`~tdflow.runs.artifact`: foundations
  (stdlib, numpy, safetensors only): file hashes, atomic JSON, the one ``.safetensors`` artefact format
  with a format/version header (policies, FB models, dynamics models).
* :mod:`~tdflow.runs.cache`: the shared cache of offline data, TD3 policies and Monte-Carlo ground truth.
* :mod:`~tdflow.runs.store`: the row store (atomic rows, resume, training fingerprints, provenance).
* :mod:`~tdflow.runs.executors`: where rows run (``local`` process pool, ``ray``), behind one interface.
"""
