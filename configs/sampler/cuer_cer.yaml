# CUER with CER: the newest transition(s) replace the last entries of every batch.
defaults: [cuer_schema]
name: cuer
cer: true
