"""trocarpose.render"""
