"""trocarpose.pose"""
