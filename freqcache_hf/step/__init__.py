"""One ``generate`` call under FreqCache, as a pipeline of stages; each takes what the one before
made and returns a new, frozen value, and none reaches back into the controller:

1. **request** (``request``): the prompt's tensors out of ``generate``'s keyword arguments; what
   the reusing ``generate`` cannot do refused in one line;
2. **plan** (``planner``, ``plan``): the prompt read and matched against the session's cache and
   frame store, the current view planned by the strategy within the age and depth bounds: a
   ``ReusePlan``, every prefill position's source and every recomputed token's reason;
3. **compute** (``compute``): the vision features the plan needs (``vision``), the gates, which
   narrow the plan on the model's own evidence (``gates``), the prefill of the recomputed
   positions (``prefill``, over :mod:`freqcache_hf.kv.engine`) and the decode (``decode``);
4. **verify** (``verify``): the margin check judges the answer; where it does not trust it, the
   planner's fallback plan (stock's own K/V only) is computed instead;
5. **commit** (``commit``): the step's K/V, depths and images kept in the session;
6. **record** (``record``): the step's record.

The model comes in as a :class:`~freqcache_hf.models.adapter.ModelAdapter`, built once per
controller, so nothing here imports Transformers. InternVLA-N1's latent pass from the cache is
``latents``.
"""
