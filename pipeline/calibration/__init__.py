"""Real-to-sim calibration: joint logs (``logs``), excitation signals (``excitation``) and the fit of
engine-neutral physical parameters to logs with MuJoCo as the model (``fit``). The stages that use
them are ``pipeline.stages.record`` and ``pipeline.stages.calibrate``."""
