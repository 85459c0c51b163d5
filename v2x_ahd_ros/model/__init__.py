"""The V2X-AHD model (torch). Import submodules directly, e.g. ``model.encoder.build_encoder``;
this package file stays import-light on purpose."""
