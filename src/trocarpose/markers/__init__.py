"""trocarpose.markers"""
