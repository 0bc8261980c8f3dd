defaults: [uniform_schema]
name: uniform
