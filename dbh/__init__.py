"""Diameter at breast height (DBH) estimation: ground model, slices, circle and cylinder fits, voting, segmentation."""
