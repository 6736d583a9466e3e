"""Writes a JPEG copy of a folder dataset (every PNG re-encoded by OpenCV at the given quality,
4:2:0 chroma), so the service's luma-only decode can be measured on real JPEG bytes:
python to_jpeg.py SRC DST QUALITY [UPSCALE] (a measuring aid; needs opencv-python-headless).
UPSCALE > 1 enlarges every frame first (bilinear), so that a query decode can scale it back down
in the DCT domain, as it does a camera-sized frame."""
import sys, os, cv2
src, dst, q = sys.argv[1], sys.argv[2], int(sys.argv[3])
up = int(sys.argv[4]) if len(sys.argv) > 4 else 1
for cond in sorted(os.listdir(src)):
    sd = os.path.join(src, cond)
    if not os.path.isdir(sd): continue
    os.makedirs(os.path.join(dst, cond), exist_ok=True)
    for f in sorted(os.listdir(sd)):
        if not f.lower().endswith('.png'): continue
        img = cv2.imread(os.path.join(sd, f), cv2.IMREAD_COLOR)
        if up > 1:
            img = cv2.resize(img, (img.shape[1] * up, img.shape[0] * up), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(os.path.join(dst, cond, f[:-4] + '.jpg'), img, [cv2.IMWRITE_JPEG_QUALITY, q])
print('done', dst)
