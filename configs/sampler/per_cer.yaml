defaults: [per_schema]
name: per
cer: true
