"""A synthetic corpus in the GENEA 2022 layout, for the default model.

The real GENEA 2022 data is licence-gated, so the default model learns from
speech made by the offline TTS engines of this machine (espeak-ng, flite,
festival) and procedural conversational motion driven by that speech. Run
``python -m recell_train.synth --help``.
"""
