# Any reconstruction model run inline: model=adapter model.target=pkg.module:Callable
# The callable takes a jaxeval.adapters.protocol.View and returns meshes (README "D5 efficiency").
# A class is instantiated once with kwargs (model loading is not timed); a function gets kwargs bound.
kind: adapter
target: ???
kwargs: {}
name: null                # model name in the results (default: the callable's name)
per_object: null          # true: one call per object (a view with that object's mask only); null: the callable's own per_object attribute
units: m                  # units of the returned meshes
warmup: 1
sample_interval_s: 0.005
