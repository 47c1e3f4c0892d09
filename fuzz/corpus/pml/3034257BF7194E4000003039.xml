<?xml version="1.0" encoding="UTF-8"?>
<!-- urn:epc:id:sgtin:0614141.812345.12345 - large carton, 152 x 102 x 76 mm -->
<PML>
  <EPC>3034257BF7194E4000003039</EPC>
  <VAL LABEL="LENGTH" UNIT="mm">152</VAL>
  <VAL LABEL="WIDTH" UNIT="mm">102</VAL>
  <VAL LABEL="HEIGHT" UNIT="mm">76</VAL>
</PML>
