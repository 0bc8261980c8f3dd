defaults: [uniform_schema]
name: uniform
cer: true
