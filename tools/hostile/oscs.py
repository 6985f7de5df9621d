import struct, socket, time
def s(x):
    b = x.encode() + b'\0'
    return b + b'\0' * ((4 - len(b) % 4) % 4)
def skeleton(stream, ft, hier):
    return s('/koma/skeleton') + s(',sds') + s(stream) + struct.pack('>d', ft) + s(hier)
def frame(stream, seq, t, values):
    blob = struct.pack('<%dd' % len(values), *values)
    return s('/koma/frame') + s(',sidb') + s(stream) + struct.pack('>i', seq) + struct.pack('>d', t) + struct.pack('>i', len(blob)) + blob
def end(stream):
    return s('/koma/end') + s(',s') + s(stream)
def hierarchy(joints, channels6=True):
    out = ["HIERARCHY", "ROOT J0", "{", "OFFSET 0 0 0", "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for i in range(1, joints):
        out += ["JOINT J%d" % i, "{", "OFFSET 0 1 0", "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    out += ["End Site", "{", "OFFSET 0 1 0", "}"]
    out += ["}"] * joints
    return "\n".join(out) + "\n"
