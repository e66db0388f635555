"""The machinery beside the release's files: everything the denoiser needs that is not the paper.

The release's modules at the top level (initialize, utilities, model, denoiser, weighted_average)
hold the paper's steps; the modules here hold what those steps stand on, each named for what it
does and each with its `__all__`:

| module | what |
|---|---|
| `errors` | the project's error classes (`KpcnError` and its kinds) and the non-finite input warning |
| `files` | writing files so that nothing already written is lost (`atomic_output`), digests, PNGs |
| `numeric` | float32's range and the clean-ups every numeric path shares (non-finite values, the clamp) |
| `exr` | buffer files (format §1): layer names, reading, checking, writing whole files |
| `bands` | buffer files a band of scanlines at a time: the `BandSource` protocol, readers, writers |
| `exposure` | the exposure rule of the datasets and of evaluation, beside its inverse |
| `variance` | the variance of a pixel mean where no spread exists (one render, 1 spp), from the image itself |
| `distribute` | the training run's tf.distribute strategy |
| `callbacks` | what a training loop does around its steps: progress, TensorBoard, validation, checkpoints |
| `validation` | the validation metrics that decide shipping (per patch, then reduced) |
| `tiling` | whole-image evaluation (`denoise_image`), exact for any image size: down the rows as a stream, or tile by tile |
| `streaming` | a component network run down a frame's rows, every convolution computed once (no tile overlap) |
| `export` | a SavedModel that loads without this repository |
| `frames` | many frames with one model: inputs, outputs, what an output was made from |

Importing this package imports none of them: `errors`, `files`, `numeric`, `exr`, `bands`,
`exposure` and `variance` need no TensorFlow (the renderer uses them); the rest do.
"""

__all__: list[str] = []
