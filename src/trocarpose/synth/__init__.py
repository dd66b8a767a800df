"""trocarpose.synth"""
