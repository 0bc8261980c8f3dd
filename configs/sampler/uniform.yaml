defaults: [sampler_schema]
name: uniform
