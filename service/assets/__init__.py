"""Builders for the shipped model assets (``grasp-service build-assets``); they need the ``assets`` extra."""
