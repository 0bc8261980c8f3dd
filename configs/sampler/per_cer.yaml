defaults: [sampler_schema]
name: per
cer: true
