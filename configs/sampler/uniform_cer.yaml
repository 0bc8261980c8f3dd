defaults: [sampler_schema]
name: uniform
cer: true
