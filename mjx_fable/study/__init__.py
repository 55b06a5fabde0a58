"""The study after the evolutions: the paper's protocol as stages (`reproduce`), its statistics
(`stats`: the two-way repeated-measures ANOVA), the report beside the paper's numbers (`report`), and
the files the stages share (`records`: stages.json, the stage tables, the saved traces), and several
studies' winners side by side (`compare`, `mjx-fable compare`).

`mjx-fable reproduce` runs it; the tests it runs are functions of `mjx_fable.experiments`, the figures
`mjx_fable.plots`, the videos `mjx_fable.render`.
"""
