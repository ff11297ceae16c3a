"""blimpjax for other libraries: the gymnasium envs (`gym`, which registers `Blimp-v0` and its
kin), their packed state (`packing`) and the matplotlib view of a flight (`render`)."""
