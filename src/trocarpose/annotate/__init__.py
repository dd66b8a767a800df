"""trocarpose.annotate"""
